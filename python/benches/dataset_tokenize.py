"""Videos/s and frame pairs/s of `moto_wgpu.dataset.tokenize` with 1 and 2 actors, interleaved
(1, 2, 1, 2, ...) on one local Ray, each run into a fresh output folder (no video skipped).
Each run's time includes its actors' start and model load.

    python python/benches/dataset_tokenize.py [--model DIR] [--stride N] [--rounds R] VIDEO...
"""

import argparse
import os
import pathlib
import statistics
import tempfile
import time

os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")

import ray  # noqa: E402

import moto_wgpu  # noqa: E402
from moto_wgpu import dataset  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[2]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", default=str(ROOT / "weights" / "demo" / "latent_motion_tokenizer"))
    ap.add_argument("--stride", type=int, default=5)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("videos", nargs="+")
    a = ap.parse_args()
    ray.init(num_cpus=os.cpu_count() + 1, include_dashboard=False, _node_ip_address="127.0.0.1", log_to_driver=False)
    print(f"adapter: {moto_wgpu.Device().name}; {len(a.videos)} videos, stride {a.stride}, model {a.model}; {os.cpu_count()} CPUs")
    runs = {1: [], 2: []}
    for r in range(a.rounds):
        for actors in (1, 2):
            with tempfile.TemporaryDirectory() as out:
                t = time.perf_counter()
                res = dataset.tokenize(a.videos, a.model, a.stride, out, actors=actors)
                dt = time.perf_counter() - t
            assert res["done"] == len(a.videos) and res["errors"] == 0, res
            runs[actors].append((dt, res["pairs"]))
            print(f"round {r} actors {actors}: {dt:.2f} s, {len(a.videos) / dt:.2f} videos/s, {res['pairs'] / dt:.1f} pairs/s")
    print("| actors | videos/s (median, range) | pairs/s (median) |\n|---|---|---|")
    for actors, rs in runs.items():
        v = [len(a.videos) / dt for dt, _ in rs]
        p = [n / dt for dt, n in rs]
        print(f"| {actors} | {statistics.median(v):.2f} ({min(v):.2f}-{max(v):.2f}) | {statistics.median(p):.1f} |")
    ray.shutdown()


if __name__ == "__main__":
    main()
