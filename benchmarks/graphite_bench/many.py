"""Describing many scans: a plain loop in one process vs ``describe_many`` on W workers, in one run.

Both describe the same files with the same extractor and write the same ``.npz`` files (checked
equal at the end); the loop uses torch's default thread count, each worker one thread. Process
start-up (importing torch and Open3D in every worker) is included in the pool's time, as a user
sees it. Default case: the first 6 fragments of 3DMatch redkitchen (2.5 cm, about 19k points
each), 2000 farthest-point seeds, bundled weights, 2 workers.

    python -m graphite_bench.many [--data ../shared/data] [--count 6] [--seeds 2000] [--workers 2]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

import graphite_features as gf
from graphite_features.batch import describe_arrays

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    p = argparse.ArgumentParser(prog=prog or "python -m graphite_bench.many", description=__doc__.splitlines()[0])
    p.add_argument("--data", default=str(DATA))
    p.add_argument("--count", type=int, default=6)
    p.add_argument("--seeds", type=int, default=2000)
    p.add_argument("--workers", type=int, default=2)
    args = p.parse_args(argv)
    files = [Path(args.data) / "scans" / "3dmatch_redkitchen" / f"cloud_bin_{i}.npy" for i in range(args.count)]
    ext = gf.GraphiteExtractor(num_seeds=args.seeds)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"{len(files)} clouds, {args.seeds} seeds each; {os.cpu_count()} cores, torch {torch.get_num_threads()} "
          f"threads in the loop, load average {load:.1f}")
    with tempfile.TemporaryDirectory() as tmp:
        loop_dir, pool_dir = Path(tmp) / "loop", Path(tmp) / "pool"
        loop_dir.mkdir()
        t0 = time.perf_counter()
        for f in files:
            np.savez(loop_dir / f"{f.stem}.npz", **describe_arrays(ext, str(f), seeds=args.seeds))
        loop_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        items = gf.describe_many(files, pool_dir, workers=args.workers, extractor=ext, seeds=args.seeds, progress=False)
        pool_s = time.perf_counter() - t0
        assert all(item.ok for item in items), [item.error for item in items if not item.ok]
        same = all(np.array_equal(np.load(loop_dir / f"{f.stem}.npz")["descriptors"],
                                  np.load(pool_dir / f"{f.stem}.npz")["descriptors"]) for f in files)
    print(f"{'method':<28}{'seconds':>9}{'clouds/s':>10}")
    print(f"{'loop, one process':<28}{loop_s:>9.1f}{len(files) / loop_s:>10.2f}")
    print(f"{f'describe_many, {args.workers} workers':<28}{pool_s:>9.1f}{len(files) / pool_s:>10.2f}")
    print(f"pool / loop speed ratio {loop_s / pool_s:.2f}; descriptors identical: {same}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
