"""Seeds per cloud against registration recall and time, on a fixed subset of real 3DMatch pairs.

Pairs: every ``--stride``-th record of ``3dmatch_redkitchen/3DMatch/gt.log`` (each record ``i j n``
and a 4x4 that maps fragment j into fragment i's frame; so ``register(j, i)`` should return it).
Every setting runs ``register`` with its defaults except the one changed (seeds per cloud, the
paper's score filter S > 0.2) on the same pairs in the same run, next to FPFH + RANSAC + ICP.
Success: RRE < 15 deg and RTE < 0.3 m (3DMatch). Validation data only: nothing here trains.

    python -m graphite_bench.seed_curve [--stride 25] [--offset 0] [--seeds 500 1000 2000 5000] [--score-seeds 2000 5000] [--threads 1] [--json F]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"


def read_gt_log(path: Path) -> list[tuple[int, int, np.ndarray]]:
    """Records ``(i, j, T)`` of a 3DMatch ``gt.log``: T (4, 4) maps fragment j into fragment i's frame."""
    lines = [line.split() for line in Path(path).read_text().splitlines() if line.strip()]
    records = []
    for k in range(0, len(lines), 5):
        i, j = int(lines[k][0]), int(lines[k][1])
        records.append((i, j, np.array([[float(v) for v in row] for row in lines[k + 1:k + 5]])))
    return records


def fixed_pairs(folder: Path, stride: int, offset: int = 0) -> list[tuple[int, int, np.ndarray]]:
    """Every ``stride``-th pair of the 3DMatch list from ``offset`` on (a fixed, spread-out subset)."""
    return read_gt_log(folder / "3DMatch" / "gt.log")[offset::stride]


def run_curve(folder: Path, stride: int, seed_counts: list[int], score_seeds: list[int], threads: int,
              log=print, offset: int = 0, fpfh: bool = True) -> list[dict]:
    import graphite_features as gf
    from graphite_features.metrics import registration_success

    pairs = fixed_pairs(folder, stride, offset)
    clouds = {}

    def cloud(k: int) -> np.ndarray:
        if k not in clouds:
            clouds[k] = np.load(folder / f"cloud_bin_{k}.npy").astype(np.float64)
        return clouds[k]

    ext = gf.default_extractor(0.025, num_threads=threads)
    settings = [("fpfh", dict(features="fpfh"))] if fpfh else []
    settings += [(f"graphite {n} seeds", dict(features=ext.replace(num_seeds=n))) for n in seed_counts]
    settings += [(f"graphite {n} seeds, S > 0.2", dict(features=ext.replace(num_seeds=n), min_score=0.2)) for n in score_seeds]
    rows = []
    for name, options in settings:
        ok, times = [], []
        for i, j, T in pairs:
            t0 = time.perf_counter()
            result = gf.register(cloud(j), cloud(i), voxel_size=0.025, num_threads=threads, viewpoint=(0, 0, 0), **options)
            times.append(time.perf_counter() - t0)
            ok.append(registration_success(np.asarray(result.transformation), T))
        row = {"setting": name, "pairs": len(pairs), "recall": float(np.mean(ok)), "successes": ok,
               "median_s": float(np.median(times)), "mean_s": float(np.mean(times)), "load": os.getloadavg()[0]}
        rows.append(row)
        log(f"{name:30s} recall {row['recall']:.3f} ({sum(ok)}/{len(ok)})  mean {row['mean_s']:.2f} s  "
            f"median {row['median_s']:.2f} s  load {row['load']:.1f}")
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(DATA))
    ap.add_argument("--stride", type=int, default=25, help="every N-th pair of the 506 (default 25: 21 pairs)")
    ap.add_argument("--offset", type=int, default=0, help="first pair of the subset (default 0)")
    ap.add_argument("--no-fpfh", action="store_true", help="skip the FPFH reference row")
    ap.add_argument("--seeds", type=int, nargs="+", default=[500, 1000, 2000, 5000])
    ap.add_argument("--score-seeds", type=int, nargs="*", default=[2000, 5000],
                    help="seed counts also run with the paper's score filter S > 0.2")
    ap.add_argument("--threads", type=int, default=1, help="threads for every setting (default 1)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    folder = Path(args.data) / "scans" / "3dmatch_redkitchen"
    print(f"pairs: every {args.stride}th from {args.offset} of {folder / '3DMatch' / 'gt.log'}; threads {args.threads}; "
          f"load {os.getloadavg()[0]:.1f}")
    rows = run_curve(folder, args.stride, args.seeds, args.score_seeds, args.threads, offset=args.offset,
                     fpfh=not args.no_fpfh)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
