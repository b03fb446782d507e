"""stepp from Python: the same numbers as the command line, NumPy in and out, errors as
Python exceptions, the GIL released while the engine works, the examples running."""

import pathlib
import runpy
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

import stepp
from conftest import PHOTO, ROOT, SETTINGS, stepp_binary


def test_the_same_numbers_as_stepp_infer(engine, checkpoint, tmp_path):
    rgb = stepp.read_image(PHOTO)
    assert rgb.dtype == np.uint8 and rgb.ndim == 3 and rgb.shape[2] == 3
    r = engine.process(rgb)
    out, segs = tmp_path / "cost.npy", tmp_path / "segs.npy"
    cmd = [str(stepp_binary()), "infer", "--image", str(PHOTO), "--model", str(checkpoint),
           "--seeded-weights", "--size", "112", "--segments", "30", "--precision", "f32",
           "--out", str(out), "--segments-out", str(segs)]
    done = subprocess.run(cmd, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    want = np.load(out)
    assert r.cost.dtype == np.float32 and r.cost.shape == rgb.shape[:2] == want.shape
    assert np.abs(r.cost - want).max() <= 1e-5
    assert np.array_equal(r.segments, np.load(segs))
    assert r.segments.dtype == np.int32 and r.segments.shape == (112, 112)
    n = int(r.segments.max()) + 1
    assert r.segment_costs.shape == (n,) and r.segment_costs.dtype == np.float32
    # the cost image is the segment costs painted back (nearest sampling, as the engine)
    h, w = rgb.shape[:2]
    ys = (np.arange(h) * 112) // h
    xs = (np.arange(w) * 112) // w
    painted = r.segment_costs[r.segments[ys][:, xs]]
    assert np.abs(painted - r.cost).max() <= 1e-5


def test_any_strides_and_the_same_result(engine):
    rgb = stepp.read_image(PHOTO)
    flipped = rgb[:, ::-1]  # a negative stride: copied once into the engine's layout
    assert not flipped.flags["C_CONTIGUOUS"]
    a = engine.process(flipped).cost
    b = engine.process(np.ascontiguousarray(flipped)).cost
    # (pooling's float atomics may differ in the last bit between runs)
    assert np.abs(a - b).max() <= 1e-6
    assert np.abs(a - engine.process(rgb).cost).max() > 1e-3  # and it did read flipped
    # a padded view (every other column of a wider array)
    wide = np.repeat(rgb, 2, axis=1)[:, ::2]
    assert np.abs(engine.process(wide).cost - engine.process(rgb).cost).max() <= 1e-6


def test_wrong_input_is_a_value_error_naming_it(engine):
    rgb = stepp.read_image(PHOTO)
    with pytest.raises(ValueError, match="dtype float32"):
        engine.process(rgb.astype(np.float32))
    with pytest.raises(ValueError, match=r"shape \[240, 320, 4\]"):
        engine.process(np.zeros(rgb.shape[:2] + (4,), np.uint8))
    with pytest.raises(ValueError, match="ndarray"):
        engine.process([[1, 2, 3]])
    with pytest.raises(ValueError, match="shape"):
        engine.process(np.zeros((4, 4), np.uint8))
    with pytest.raises(ValueError, match="backend"):
        stepp.Engine("x.pth", weights="seeded", backend="tpu")


def test_a_missing_file_is_file_not_found(checkpoint, tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.pth"):
        stepp.Engine(tmp_path / "nope.pth", **SETTINGS)
    with pytest.raises(FileNotFoundError, match="no-such-weights"):
        stepp.Engine(checkpoint, weights=tmp_path / "no-such-weights.pth", size=112)
    with pytest.raises(FileNotFoundError, match="nope.png"):
        stepp.read_image(tmp_path / "nope.png")
    bad = tmp_path / "bad.pth"
    bad.write_bytes(b"not a checkpoint at all")
    with pytest.raises(ValueError, match="bad.pth"):
        stepp.Engine(bad, **SETTINGS)


def test_the_gil_is_released_while_the_engine_works(engine):
    rgb = stepp.read_image(PHOTO)
    engine.process(rgb)  # warm
    ticks = [0]
    stop = threading.Event()

    def count():
        while not stop.is_set():
            ticks[0] += 1

    t = threading.Thread(target=count)
    t.start()
    time.sleep(0.05)
    before = ticks[0]
    r = engine.process(rgb)
    during = ticks[0] - before
    stop.set()
    t.join()
    # a Python thread kept running while process() ran: with the GIL held it could not
    # have counted past the switch interval's worth
    assert r.engine_ms > 5 and during > 1000, (r.engine_ms, during)


def test_a_frame_written_during_process_gives_the_frame_as_it_was_at_the_call(engine):
    """Another thread rewrites the array while process() runs without the GIL: the result
    is that of the array as it was at the call (it is copied in while the GIL is held),
    never of a mix of what the writer wrote."""
    photo = stepp.read_image(PHOTO)
    a = np.ascontiguousarray(np.repeat(np.repeat(photo, 4, axis=0), 4, axis=1)[:720])
    b = np.ascontiguousarray(a[::-1, ::-1])  # a camera frame of 1280x720, and turned over
    want = [engine.process(a).cost, engine.process(b).cost]
    assert np.abs(want[0] - want[1]).max() > 0.1  # a mix would show
    arr = a.copy()
    # each write through a memoryview is one memcpy with the GIL held, so whenever
    # process() starts, arr holds a or b, whole
    view = memoryview(arr).cast("B")
    frames = [a.tobytes(), b.tobytes()]
    stop = threading.Event()
    writes = [0]

    def rewrite():
        while not stop.is_set():
            view[:] = frames[writes[0] % 2]
            writes[0] += 1

    t = threading.Thread(target=rewrite)
    t.start()
    try:
        got = [engine.process(arr).cost for _ in range(4)]
    finally:
        stop.set()
        t.join()
    assert writes[0] > 8, writes[0]  # the writer ran while the engine worked
    for cost in got:
        # (pooling's float atomics may differ in the last bit between runs)
        assert min(np.abs(cost - w).max() for w in want) <= 1e-6


def test_two_threads_share_one_engine_and_get_their_own_frames(engine):
    rgb = stepp.read_image(PHOTO)
    frames = [np.roll(rgb, 9 * i, axis=1).copy() for i in range(4)]
    want = [engine.process(f).cost for f in frames]
    got = {}

    def work(k):
        for i in range(4):
            j = (k + i) % 4
            got[(k, i)] = (j, engine.process(frames[j]).cost)

    threads = [threading.Thread(target=work, args=(k,)) for k in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(got) == 8
    for (j, cost) in got.values():
        assert np.abs(cost - want[j]).max() <= 1e-6


def test_the_examples_run(checkpoint, tmp_path, monkeypatch):
    ex = ROOT / "examples" / "python"
    monkeypatch.setattr(sys, "argv", ["camera_loop.py", str(checkpoint), "--frames", "3",
                                      "--size", "112", "--segments", "30", "--seeded-weights"])
    g = runpy.run_path(str(ex / "camera_loop.py"), run_name="__main__")
    assert g["frames_done"] == 3
    node = runpy.run_path(str(ex / "ros1_node_core.py"))
    core = node["TraversabilityCore"](checkpoint, **SETTINGS)
    rgb = stepp.read_image(PHOTO)
    msg = node["FakeImageMsg"].from_array(rgb, "bgr8")
    cost_msg, segments = core.on_image(msg)
    assert cost_msg.encoding == "32FC1" and (cost_msg.height, cost_msg.width) == rgb.shape[:2]
    assert cost_msg.header is msg.header and segments.shape == (112, 112)
    # the BGR message gives the RGB photo's cost: the channels are put right once
    want = core.engine.process(rgb).cost
    got = np.frombuffer(cost_msg.data, "<f4").reshape(rgb.shape[:2])
    assert np.abs(got - want).max() <= 1e-6


def test_the_readme_example_runs(checkpoint, tmp_path, monkeypatch):
    """examples/python/minimal.py (the README's "Use it from Python") as written, with the
    stepp-all checkpoint where `stepp weights fetch` puts it and a photo beside it; only
    the DINOv2 weights are seeded (none can be downloaded here) and the size kept small."""
    import shutil

    weights = tmp_path / "weights"
    weights.mkdir()
    shutil.copy(checkpoint, weights / checkpoint.name)
    shutil.copy(PHOTO, tmp_path / "photo.jpg")  # decoded by its content, not its name
    monkeypatch.setenv("STEPP_WEIGHTS_DIR", str(weights))
    monkeypatch.chdir(tmp_path)
    real = stepp.Engine
    monkeypatch.setattr(stepp, "Engine", lambda **kw: real(**kw, **SETTINGS))
    runpy.run_path(str(ROOT / "examples" / "python" / "minimal.py"))
