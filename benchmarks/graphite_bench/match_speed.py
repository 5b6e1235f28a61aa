"""Descriptor matching speed: ``graphite_features.matching.match`` against a SciPy KD-tree, side by side.

Usage: ``python -m graphite_bench.match_speed [--n 5000] [--dim 32] [--repeats 3]``. Both search the
same random unit descriptors; the script checks that they find the same matches and prints the
best-of-repeats time of each and their ratio.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np
from scipy.spatial import cKDTree

from graphite_features.matching import match


def kdtree_match(a: np.ndarray, b: np.ndarray, mutual: bool) -> np.ndarray:
    """The KD-tree matcher ``match`` used before: (K, 2) int32 (A index, B index)."""
    _, ab = cKDTree(b).query(a, k=1, workers=-1)
    rows = np.arange(len(a))
    if mutual:
        _, ba = cKDTree(a).query(b, k=1, workers=-1)
        keep = ba[ab] == rows
        rows, ab = rows[keep], ab[keep]
    return np.stack([rows, ab], axis=1).astype(np.int32)


def best_time(fn, repeats: int) -> tuple[float, np.ndarray]:
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return min(times), out


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    ap = argparse.ArgumentParser(prog=prog or "python -m graphite_bench.match_speed", description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=5000, help="descriptors per side")
    ap.add_argument("--dim", type=int, default=32)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    a, b = (rng.standard_normal((args.n, args.dim)).astype(np.float32) for _ in range(2))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    print(f"{args.n} x {args.n} unit descriptors, {args.dim}-D, {os.cpu_count()} CPUs, "
          f"load average {os.getloadavg()[0]:.2f}, best of {args.repeats}")
    for mutual in (False, True):
        t_new, m_new = best_time(lambda m=mutual: match(a, b, mutual=m), args.repeats)
        t_old, m_old = best_time(lambda m=mutual: kdtree_match(a, b, m), args.repeats)
        same = np.array_equal(m_new, m_old)
        print(f"mutual={mutual!s:5}  KD-tree {t_old:7.3f} s   match {t_new:7.3f} s   "
              f"speed-up x{t_old / t_new:5.1f}   {len(m_new)} matches, identical: {same}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
