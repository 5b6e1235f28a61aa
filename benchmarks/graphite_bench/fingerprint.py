"""Record the extractor's outputs on the 3DMatch pair, and compare two records bit for bit.

A refactor that must not change results is checked by recording before and after::

    OMP_NUM_THREADS=1 python -m graphite_bench.fingerprint record before.npz --data ../shared/data
    ... change the code ...
    OMP_NUM_THREADS=1 python -m graphite_bench.fingerprint record after.npz --data ../shared/data
    python -m graphite_bench.fingerprint compare before.npz after.npz

Recorded for both clouds of the pair: keypoints, descriptors, scores and seeds of
``GraphiteExtractor().compute`` (5000 farthest-point seeds, default radius), with and without the
sensor position, and of the objects model; ``compute_descriptors``; the drop-in
``compute_graphite_feature`` on 2000 points. For the pair: the transformation and fitness of
``register`` with Graphite and with FPFH (seed 0), with and without the sensor, and with the
objects model.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from graphite_features import GraphiteExtractor, compute_graphite_feature, register
from graphite_features.errors import InvalidArgumentError

from .protocols import load_3dmatch_pair


def record(out: Path, data: Path, weights=None) -> dict[str, np.ndarray]:
    """Describe both clouds of ``data/scans/3dmatch_pair`` and save the arrays to ``out`` (.npz)."""
    src, ref, _ = load_3dmatch_pair(data / "scans" / "3dmatch_pair")
    ext = GraphiteExtractor(weights=weights)
    facing = GraphiteExtractor(weights=weights, viewpoint=(0.0, 0.0, 0.0))
    objects = GraphiteExtractor(weights="graphite-objects", num_seeds=1000)
    arrays: dict[str, np.ndarray] = {}
    for name, points in (("src", src), ("ref", ref)):
        for tag, extractor in (("", ext), ("_sensor", facing), ("_objects", objects)):
            f = extractor.compute(points)
            arrays.update({f"{name}{tag}_kp": f.keypoints, f"{name}{tag}_desc": f.descriptors,
                           f"{name}{tag}_score": f.scores, f"{name}{tag}_seeds": f.seeds})
        arrays[f"{name}_desc_only"] = ext.compute_descriptors(points)
        drop_in = compute_graphite_feature(points, None, np.arange(0, len(points), max(1, len(points) // 2000)),
                                           weights=weights, viewpoint=(0.0, 0.0, 0.0))
        arrays[f"{name}_drop_in"] = np.asarray(drop_in.data)
    runs = {"graphite": dict(features=weights or "graphite"), "fpfh": dict(features="fpfh"),
            "graphite_sensor": dict(features=weights or "graphite", viewpoint=(0.0, 0.0, 0.0)),
            "fpfh_sensor": dict(features="fpfh", viewpoint=(0.0, 0.0, 0.0)),
            "objects": dict(features="graphite-objects")}
    for tag, options in runs.items():
        result = register(src, ref, seed=0, **options)
        arrays[f"register_{tag}"] = np.append(np.asarray(result.transformation).ravel(), result.fitness)
    np.savez(out, **arrays)
    return arrays


def compare(a: Path, b: Path) -> list[str]:
    """Lines describing every array that differs between two records (empty: bit-identical).

    Raises:
        InvalidArgumentError: a record that is missing or not an ``.npz`` file.
    """
    for path in (a, b):
        if not Path(path).is_file():
            raise InvalidArgumentError(f"no fingerprint record at {str(path)!r}: write one with 'graphite bench fingerprint record'")
    try:
        x, y = np.load(a), np.load(b)
    except (OSError, ValueError) as exc:
        raise InvalidArgumentError(f"a fingerprint record is not a readable .npz file ({exc})") from None
    with x, y:
        if set(x.files) != set(y.files):
            return [f"different arrays: {sorted(set(x.files) ^ set(y.files))}"]
        return [f"{k}: max |difference| {np.abs(x[k].astype(np.float64) - y[k].astype(np.float64)).max():.3g}"
                for k in sorted(x.files) if not np.array_equal(x[k], y[k])]


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    ap = argparse.ArgumentParser(prog=prog or "python -m graphite_bench.fingerprint", description=__doc__.split("\n")[0])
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
