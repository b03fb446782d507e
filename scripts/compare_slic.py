"""SLIC quality and speed: stepp's GPU SLIC against fast_slic 0.4.0 (what the authors ran)
and scikit-image's slic, on photographs that scikit-image ships, resized to 700x700 with
cv2.resize(INTER_LINEAR) as the pipeline does.

Needs: pip install numpy scipy scikit-image opencv-python-headless cython
       pip install --no-build-isolation fast-slic==0.4.0
Run:   cargo build --release && python3 scripts/compare_slic.py [--stepp target/release/stepp] [--json OUT]
Prints a Markdown table of segments, connectivity, explained colour variation
(1 - within-segment variance / total variance, RGB) and ms per image; --json writes the same
rows with the machine, date and command, a results file for benches/results/ (the book's
table in numerics.md is written from one by scripts/bench_tables.py).
"""
import argparse
import datetime
import json
import os
import subprocess
import tempfile
import time

import cv2
import numpy as np
from scipy import ndimage
from skimage import data
from skimage.segmentation import slic as sk_slic
from fast_slic import Slic

PHOTOS = ["astronaut", "chelsea", "coffee", "rocket"]


def explained_variation(img, labels):
    x = img.reshape(-1, 3).astype(np.float64)
    lab = labels.reshape(-1)
    total = ((x - x.mean(0)) ** 2).sum()
    counts = np.bincount(lab)
    within = 0.0
    for c in range(3):
        sums = np.bincount(lab, x[:, c])
        sq = np.bincount(lab, x[:, c] ** 2)
        nz = counts > 0
        within += (sq[nz] - sums[nz] ** 2 / counts[nz]).sum()
    return 1.0 - within / total


def all_connected(labels):
    for l in np.unique(labels):
        _, n = ndimage.label(labels == l)  # 4-connectivity
        if n != 1:
            return False
    return True


def timed(fn, reps=5):
    fn()
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        out = fn()
        ts.append((time.perf_counter() - t) * 1e3)
    return out, float(np.median(ts))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--stepp", default=os.path.join(os.path.dirname(__file__), "..", "target", "release", "stepp"))
    ap.add_argument("--json", help="write the rows, machine, date and command here")
    args = ap.parse_args()
    rows = []
    tmp = tempfile.mkdtemp()
    for name in PHOTOS:
        img = cv2.resize(getattr(data, name)(), (700, 700), interpolation=cv2.INTER_LINEAR)
        png = os.path.join(tmp, f"{name}.png")
        cv2.imwrite(png, cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        fs, fs_ms = timed(lambda: Slic(num_components=400, compactness=15).iterate(np.ascontiguousarray(img)))
        sk, sk_ms = timed(lambda: sk_slic(img, n_segments=400, start_label=0), reps=2)
        out = os.path.join(tmp, f"{name}.npy")
        res = subprocess.run([args.stepp, "slic", "--image", png, "--size", "700", "--out", out, "--repeat", "5"],
                             check=True, capture_output=True, text=True).stdout
        st_ms = float([l.split()[1] for l in res.splitlines() if l.startswith("slic_ms_median")][0])
        st = np.load(out)
        for method, lab, ms in (("stepp (GPU)", st, st_ms), ("fast_slic 0.4.0", fs, fs_ms), ("scikit-image", sk, sk_ms)):
            rows.append((name, method, len(np.unique(lab)), all_connected(lab), explained_variation(img, lab), ms))
    print("| photo | method | segments | all connected | explained variation | ms |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r[0]} | {r[1]} | {r[2]} | {'yes' if r[3] else 'no'} | {r[4]:.4f} | {r[5]:.1f} |")
    if args.json:
        model = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo")
                      if l.startswith("model name")), os.uname().machine)
        adapter = subprocess.run([args.stepp, "adapters"], capture_output=True, text=True).stdout
        report = {
            "machine": f"{model}, {os.cpu_count()} cores",
            "date": datetime.datetime.now(datetime.timezone.utc).date().isoformat(),
            "command": "python3 scripts/compare_slic.py",
            "adapter": adapter.splitlines()[0] if adapter else "",
            "slic_compare": {"size": 700, "rows": [
                {"photo": r[0], "method": r[1], "segments": r[2], "all_connected": bool(r[3]),
                 "explained_variation": r[4], "ms": r[5]} for r in rows]},
        }
        with open(args.json, "w") as f:
            json.dump(report, f, indent=2)
            f.write("\n")


if __name__ == "__main__":
    main()
