"""Graphite's figures for one weights file, for the experiment table of docs/model_card.md.

Runs the harness's own benchmarks with Graphite only (FPFH's rows do not depend on the weights:
they come from one full ``graphite bench --parts 3dmatch dragon`` run): redkitchen 3DMatch and
3DLoMatch (``graphite_bench.threedmatch``), the dragon range scans (``graphite_bench.dragon``)
and the held-out objects (``graphite_bench.tasks.object_registration``, 5 poses per mesh as in
the model card). Run from the repository root (the defaults of ``--data`` and ``--cache`` are
relative to it)::

    OMP_NUM_THREADS=1 python -m graphite_bench.evaluate_candidate runs/mixed.pt --out runs/bench/mixed

``--viewpoint`` tells the extractor the redkitchen sensor position (each fragment's origin), as
``graphite bench --viewpoint`` does; the dragon and the objects have no single sensor and are
described without one. ``--screen`` scores redkitchen feature matching only (no RANSAC, no
dragon, no objects): the quick look used to choose among variants.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import graphite_features as gf
from graphite_train.meshes import read_mesh_split

from . import dragon, threedmatch
from .tasks import object_registration

KEYS = ("fmr", "fmr_mutual", "inlier_ratio", "inlier_ratio_mutual", "rr", "pairs")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m graphite_bench.evaluate_candidate", description=__doc__.splitlines()[0])
    p.add_argument("weights", help="weights file, or 'bundled'")
    p.add_argument("--out", required=True)
    p.add_argument("--data", default="../shared/data")
    p.add_argument("--cache", default="runs/bench/cache")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--quick", action="store_true", help="the harness's quick subsets (a smoke test)")
    p.add_argument("--viewpoint", action="store_true", help="redkitchen: the sensor is at each fragment's origin")
    p.add_argument("--screen", action="store_true", help="redkitchen FMR and inlier ratios only")
    p.add_argument("--radius-voxels", type=float, default=None,
                   help="Graphite patch radius in voxels: redkitchen (2.5 cm) and dragon (2 mm); default: the file's own (10 without settings)")
    args = p.parse_args(argv)
    weights = None if args.weights == "bundled" else args.weights
    out = Path(args.out)
    row: dict = {"weights": args.weights}
    t0 = time.perf_counter()
    r = threedmatch.evaluate(weights, args.data, out, methods=("graphite",), quick=args.quick, cache=args.cache,
                             patch_radius=None if args.radius_voxels is None else args.radius_voxels * threedmatch.VOXEL,
                             viewpoint=args.viewpoint, register=not args.screen, workers=args.workers, progress=False,
                             log=lambda m: None)
    for name in ("3DMatch", "3DLoMatch"):
        row[name] = {k: r["summary"][name]["graphite"][k] for k in KEYS if k in r["summary"][name]["graphite"]}
    if args.screen:
        row["eval_s"] = time.perf_counter() - t0
        print(json.dumps(row))
        return 0
    d = dragon.evaluate(weights, args.data, out, methods=("graphite",), quick=args.quick, cache=args.cache,
                        workers=args.workers, progress=False, log=lambda m: None, patch_radius_voxels=args.radius_voxels)
    row["dragon"] = {k: v for k, v in d["summary"]["dragon"]["graphite"].items() if k in KEYS}
    held_out = read_mesh_split(Path(args.data) / "meshes").held_out
    obj = object_registration(held_out, features="graphite", extractor=gf.GraphiteExtractor(weights=weights),
                              pairs_per_mesh=1 if args.quick else 5, seed=0, noise_sigma=0.01, resample_target=True)
    row["objects"] = {k: obj[k] for k in ("success_rate", "adds_success_rate", "rot_mae")}
    row["eval_s"] = time.perf_counter() - t0
    out.mkdir(parents=True, exist_ok=True)
    (out / "row.json").write_text(json.dumps(row, indent=2))
    print(json.dumps(row))
    return 0


if __name__ == "__main__":
    sys.exit(main())
