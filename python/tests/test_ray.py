"""stepp.ray on a local Ray cluster of 2 CPUs: three bags (one corrupt) through
extract_bags, a worker killed mid-bag, reruns; the datasets equal `stepp extract`'s, and
the per-bag folders train as one sequential extraction. Where scripts/test installed Ray
(STEPP_REQUIRE_RAY=1) a missing Ray fails instead of skipping."""

import json
import os
import threading
import time

import pytest

from conftest import EXTRACT, extract_flags, stepp_cli

if os.environ.get("STEPP_REQUIRE_RAY") == "1":
    import ray  # noqa: F401  (required here: an ImportError fails the module)
else:
    ray = pytest.importorskip("ray", reason="Ray is not installed (pip install 'stepp[ray]')")

import stepp  # noqa: E402
import stepp.ray  # noqa: E402
from test_offline import read_safetensors, same_dataset  # noqa: E402


@pytest.fixture(scope="module")
def cluster():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def frames_done(folder):
    try:
        with open(os.path.join(folder, "meta.json")) as f:
            return sum(len(v) for v in json.load(f)["frames_done"].values())
    except (OSError, ValueError, KeyError):
        return 0


def test_extract_bags_a_corrupt_bag_a_killed_worker_and_reruns(cluster, walks, tmp_path):
    bags = [walks["walk_a"], walks["walk_b"], walks["corrupt"]]
    out = tmp_path / "datasets"
    partial_b = str(out / "walk_b.partial")
    workers, events, killed = {}, [], []

    def progress(e):
        events.append(e)
        if e["event"] == "started":
            workers[e["bag"]] = e["worker"]

    def kill_b_mid_bag():
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and frames_done(partial_b) < 2:
            time.sleep(0.005)
        if walks["walk_b"] in workers:
            ray.kill(ray.get_actor(workers[walks["walk_b"]]))
            killed.append(frames_done(partial_b))

    killer = threading.Thread(target=kill_b_mid_bag)
    killer.start()
    first = stepp.ray.extract_bags(bags, out, num_cpus=1, progress=progress, **EXTRACT)
    killer.join()
    assert list(first) == bags
    a, b, c = (first[x] for x in bags)
    assert a == {"ok": True, "dataset": str(out / "walk_a"), "rows": a["rows"],
                 "skipped": False}
    # the killed bag: reported, its folder unfinished (nothing named walk_b), resumable
    assert killed and killed[0] < 48, killed
    assert b["ok"] is False and "walk_b" in b["error"] and "died" in b["error"], b
    assert not (out / "walk_b").exists() and 0 < frames_done(partial_b) < 48
    # the corrupt one: reported, not raised, naming the bag and the cause
    assert c["ok"] is False and "corrupt.mcap" in c["error"], c
    assert {e["event"] for e in events} >= {"started", "finished"}
    assert sorted(e["bag"] for e in events if e["event"] == "finished") == sorted(bags)

    second = stepp.ray.extract_bags(bags, out, num_cpus=1, **EXTRACT)
    assert second[bags[0]]["skipped"] is True and second[bags[0]]["rows"] == a["rows"]
    assert second[bags[1]]["ok"] is True and second[bags[1]]["skipped"] is False
    assert second[bags[2]] == {"ok": False, "error": c["error"]}
    assert not os.path.exists(partial_b)

    third = stepp.ray.extract_bags(bags, out, num_cpus=1, **EXTRACT)
    assert all(third[x]["skipped"] for x in bags[:2]) and third[bags[2]]["ok"] is False
    # other settings over a finished folder: refused for that bag, naming what differs
    other = stepp.ray.extract_bags(bags[:1], out, workers=1, **{**EXTRACT, "every": 2})
    assert other[bags[0]]["ok"] is False and "other settings" in other[bags[0]]["error"]

    # the good bags' folders equal `stepp extract`'s, row for row, feature for feature:
    # one sequential extraction of both (walk_b first), each bag's rows in turn
    seq = tmp_path / "sequential"
    stepp_cli("extract", "--bag", bags[1], "--bag", bags[0], "--out", seq, *extract_flags())
    seq_ds = stepp.Dataset(seq)
    for bag, r in zip(bags[:2], (a, second[bags[1]])):
        got = stepp.Dataset(out / os.path.basename(bag)[:-5])
        assert len(got) == third[bag]["rows"] > 0
        same_dataset(got, seq_ds, rows=[i for i, x in enumerate(seq_ds.rows)
                                        if x["bag"] == bag])

    # merged: `stepp train` over the per-bag folders gives one sequential extraction's
    # model (the same rows in one order, the same time split within each bag)
    per_bag = [str(out / "walk_a"), str(out / "walk_b")]
    flags = ["--epochs", 10, "--arch", "64-32-64"]
    merged = json.loads(stepp_cli("train", "--dataset", per_bag[0], "--dataset", per_bag[1],
                                  "--out", tmp_path / "merged.safetensors", *flags).stdout)
    once = json.loads(stepp_cli("train", "--dataset", seq, "--out",
                                tmp_path / "once.safetensors", *flags).stdout)
    for k in ("train_rows", "val_rows", "val_frames", "train_frames", "gap_rows", "best_epoch"):
        assert merged[k] == once[k], k
    m, o = (read_safetensors(tmp_path / f"{n}.safetensors") for n in ("merged", "once"))
    assert all(abs(m[k] - o[k]).max() <= 1e-4 for k in o)
