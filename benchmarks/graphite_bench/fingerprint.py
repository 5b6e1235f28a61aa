"""Record the extractor's outputs on the 3DMatch pair, and compare two records bit for bit.

A refactor that must not change results is checked by recording before and after::

    OMP_NUM_THREADS=1 python -m graphite_bench.fingerprint record before.npz --data ../shared/data
    ... change the code ...
    OMP_NUM_THREADS=1 python -m graphite_bench.fingerprint record after.npz --data ../shared/data
    python -m graphite_bench.fingerprint compare before.npz after.npz

Recorded: keypoints, descriptors, scores and seeds of ``GraphiteExtractor().compute`` (5000
farthest-point seeds, default radius) and ``compute_descriptors`` for both clouds of the pair, and the
transformation and fitness of ``register`` on the pair with Graphite and with FPFH (seed 0).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from graphite_features import GraphiteExtractor, register

from .protocols import load_3dmatch_pair


def record(out: Path, data: Path, weights=None) -> dict[str, np.ndarray]:
    """Describe both clouds of ``data/scans/3dmatch_pair`` and save the arrays to ``out`` (.npz)."""
    src, ref, _ = load_3dmatch_pair(data / "scans" / "3dmatch_pair")
    ext = GraphiteExtractor(weights=weights)
    arrays: dict[str, np.ndarray] = {}
    for name, points in (("src", src), ("ref", ref)):
        f = ext.compute(points)
        arrays.update({f"{name}_kp": f.keypoints, f"{name}_desc": f.descriptors, f"{name}_score": f.scores,
                       f"{name}_seeds": f.seeds, f"{name}_desc_only": ext.compute_descriptors(points)})
    for features in ("graphite", "fpfh"):
        result = register(src, ref, features=(weights or "graphite") if features == "graphite" else features, seed=0)
        arrays[f"register_{features}"] = np.append(np.asarray(result.transformation).ravel(), result.fitness)
    np.savez(out, **arrays)
    return arrays


def compare(a: Path, b: Path) -> list[str]:
    """Lines describing every array that differs between two records (empty: bit-identical)."""
    with np.load(a) as x, np.load(b) as y:
        if set(x.files) != set(y.files):
            return [f"different arrays: {sorted(set(x.files) ^ set(y.files))}"]
        return [f"{k}: max |difference| {np.abs(x[k].astype(np.float64) - y[k].astype(np.float64)).max():.3g}"
                for k in sorted(x.files) if not np.array_equal(x[k], y[k])]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m graphite_bench.fingerprint", description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="command", required=True)
    r = sub.add_parser("record")
    r.add_argument("out")
    r.add_argument("--data", required=True, help="the data folder (in the repository: ../shared/data)")
    r.add_argument("--weights", default=None)
    c = sub.add_parser("compare")
    c.add_argument("a")
    c.add_argument("b")
    args = ap.parse_args(argv)
    if args.command == "record":
        record(Path(args.out), Path(args.data), args.weights)
        print(f"wrote {args.out}")
        return 0
    diffs = compare(Path(args.a), Path(args.b))
    print("\n".join(diffs) if diffs else "bit-identical")
    return 1 if diffs else 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
