"""Throughput per Ray worker (README, "Many bags"): stepp.ray.extract_bags over the given bags
(comma-separated) at SIZE, FRAMES frames each, with 1 then 2 workers, seeded ViT-S/14.

    python scripts/ray_throughput.py a.mcap,b.mcap,c.mcap,d.mcap 112 8
"""
import sys, time, os, shutil, logging
import ray, stepp, stepp.ray
bags = sys.argv[1].split(",")
size = int(sys.argv[2])
frames = int(sys.argv[3])
ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
for workers in (1, 2):
    out = f"/tmp/stepp-ray-throughput/out{workers}"
    shutil.rmtree(out, ignore_errors=True)
    t = time.time()
    r = stepp.ray.extract_bags(bags, out, workers=workers, num_cpus=1, weights="seeded", size=size, segments=100)
    dt = time.time() - t
    assert all(v["ok"] for v in r.values()), r
    n = frames * len(bags)
    print(f"{workers} worker(s): {n} frames in {dt:.1f} s: {n/dt:.2f} frames/s, {n/dt/workers:.2f} per worker (actor start and engine load included)", flush=True)
