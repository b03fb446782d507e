"""The offline half from Python: stepp.extract equals `stepp extract` (rows, features,
folder, resumption), stepp.Dataset reads it, stepp.train equals `stepp train`, and per-bag
datasets train exactly as one sequential extraction of the same bags."""

import json
import logging
import struct
import threading

import numpy as np
import pytest

import stepp
from conftest import EXTRACT, extract_flags, stepp_cli


def read_safetensors(path):
    """The tensors of a .safetensors file (a JSON header, then raw little-endian data)."""
    raw = open(path, "rb").read()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8:8 + n])
    out = {}
    for name, t in header.items():
        if name == "__metadata__":
            continue
        assert t["dtype"] == "F32", t
        a, b = t["data_offsets"]
        out[name] = np.frombuffer(raw[8 + n + a:8 + n + b], "<f4").reshape(t["shape"])
    return out


def same_dataset(got, want, rows=None):
    """Row for row and feature for feature (pooling's float atomics: within 1e-5)."""
    want_rows, want_feats = want.rows, want.features
    if rows is not None:
        want_rows = [want.rows[i] for i in rows]
        want_feats = want.features[rows]
    assert got.rows == want_rows
    assert got.features.dtype == np.float32 and got.features.shape == (len(got), got.dim)
    assert np.abs(got.features - want_feats).max() <= 1e-5


@pytest.fixture(scope="module")
def cli_dataset(walks, tmp_path_factory):
    """`stepp extract` of walk_b then walk_a into one folder."""
    out = tmp_path_factory.mktemp("cli") / "ds"
    stepp_cli("extract", "--bag", walks["walk_b"], "--bag", walks["walk_a"], "--out", out,
              *extract_flags())
    return stepp.Dataset(out)


def test_extract_equals_stepp_extract_and_resumes_the_same_way(walks, cli_dataset, tmp_path,
                                                               caplog):
    bags = [walks["walk_b"], walks["walk_a"]]
    ds = cli_dataset
    assert len(ds) > 20 and ds.dim == 64 and ds.features.shape == (len(ds), 64)
    assert ds.extractor["size"] == 56 and ds.extractor["segments"] == 12
    assert set(ds.rows[0]) == {"bag", "stamp_ns", "segment", "segment_pixels", "path_pixels"}
    assert {r["bag"] for r in ds.rows} == set(bags)

    # stopped by its progress callback after 5 frames, with a thread counting beside it
    out = tmp_path / "ds"
    events, ticks, stop = [], [0], threading.Event()

    def count():
        while not stop.is_set():
            ticks[0] += 1

    def stop_after_5(e):
        events.append(e)
        if e.get("frames_done") == 5:
            raise KeyError("enough")

    t = threading.Thread(target=count)
    t.start()
    try:
        with pytest.raises(KeyError, match="enough"):
            stepp.extract(bags, out, progress=stop_after_5, **EXTRACT)
    finally:
        stop.set()
        t.join()
    assert [e["frames_done"] for e in events] == [1, 2, 3, 4, 5]
    assert events[0]["bag"] == bags[0] and events[0]["frames_total"] == 48
    # the GIL was released while frames were extracted
    assert ticks[0] > 10000, ticks
    partial = stepp.Dataset(out)
    assert 0 < len(partial) < len(ds)
    assert len({r["stamp_ns"] for r in partial.rows}) == 5
    same_dataset(partial, ds, rows=list(range(len(partial))))

    # resumed, without a callback: progress goes to logging, once per bag at least
    with caplog.at_level(logging.INFO, logger="stepp.extract"):
        got = stepp.extract(bags, out, **EXTRACT)
    assert isinstance(got, stepp.Dataset) and len(got) == len(ds)
    same_dataset(got, ds)
    lines = [r.getMessage() for r in caplog.records if r.name == "stepp.extract"]
    first = sum(r["bag"] == bags[0] for r in ds.rows)
    assert any(m.startswith(f"{bags[0]}: {first} rows (43 frames") for m in lines), lines
    assert any(m.startswith(f"{bags[1]}: {len(ds)} rows (24 frames") for m in lines), lines
    # and a folder made with other settings is refused, naming it
    with pytest.raises(ValueError, match="use another --out"):
        stepp.extract(bags[1], out, **{**EXTRACT, "segments": 20})


def test_train_equals_stepp_train_and_per_bag_datasets_train_as_one(walks, cli_dataset,
                                                                     tmp_path):
    train = dict(epochs=15, arch="64-32-64")
    cli_model = tmp_path / "cli.safetensors"
    done = stepp_cli("train", "--dataset", cli_dataset.path, "--out", cli_model,
                     "--epochs", 15, "--arch", "64-32-64")
    cli_summary = json.loads(done.stdout)
    events = []
    py_model = tmp_path / "py.safetensors"
    summary = stepp.train(cli_dataset, py_model, progress=events.append, **train)
    assert [e["epoch"] for e in events] == list(range(1, summary["epochs_run"] + 1))
    assert {k: v for k, v in summary.items() if k != "model"} == \
        {k: v for k, v in cli_summary.items() if k != "model"}
    assert (tmp_path / "py.loss.png").exists() and (tmp_path / "py.summary.json").exists()
    cli_w, py_w = read_safetensors(cli_model), read_safetensors(py_model)
    assert cli_w.keys() == py_w.keys() and all(np.array_equal(cli_w[k], py_w[k]) for k in cli_w)

    # one folder per bag (walk_a, then walk_b: the other order than cli_dataset's)
    per_bag = [stepp.extract(walks[b], tmp_path / b, **EXTRACT) for b in ("walk_a", "walk_b")]
    assert sum(len(d) for d in per_bag) == len(cli_dataset)
    merged = stepp.train(per_bag, tmp_path / "merged.safetensors", **train)
    for k in ("train_rows", "val_rows", "val_frames", "train_frames", "gap_rows", "epochs_run",
              "best_epoch"):
        assert merged[k] == summary[k], k
    # the same rows in one order whatever folders they came in: the same model (to the
    # features' float-atomic rounding)
    m_w = read_safetensors(tmp_path / "merged.safetensors")
    assert all(np.abs(m_w[k] - py_w[k]).max() <= 1e-4 for k in py_w)
    assert abs(merged["best_val_loss"] - summary["best_val_loss"]) <= 1e-5 * summary["best_val_loss"]
