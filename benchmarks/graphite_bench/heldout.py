"""Held-out objects: a model against Open3D FPFH with its radius swept, on the meshes training never saw.

Objects: the meshes that training held out (graphite_train.meshes.read_mesh_split), unit-normalised, 1024
points, DCP poses (<= 45 deg per axis, translation in [-0.5, 0.5]), target resampled
independently with gaussian noise sigma 0.01 clipped at 0.05. FPFH's radius is swept and its best
used. Scans: inlier ratio of descriptor matches on ../shared/data/scans/3dmatch_pair.

    python -m graphite_bench.heldout [--weights PATH] [--pairs-per-mesh 10] [--radius-scales 1 0.75]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

import graphite_features as gf
from graphite_bench.protocols import load_3dmatch_pair
from graphite_bench.tasks import best_fpfh_radius, object_registration, scan_descriptor_matching
from graphite_train.meshes import read_mesh_split

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"  # beside a checkout of the repository


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    ap = argparse.ArgumentParser(prog=prog or "python -m graphite_bench.heldout", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--weights", default=None)
    ap.add_argument("--pairs-per-mesh", type=int, default=10)
    ap.add_argument("--data", default=str(DATA))
    ap.add_argument("--json", default=None, help="also write the results here")
    ap.add_argument("--radius-scales", type=float, nargs="+", default=[1.0], metavar="S",
                    help="Graphite patch radii as multiples of the model's (default 1: one radius)")
    args = ap.parse_args(argv)
    data = Path(args.data)
    held_out = read_mesh_split(data / "meshes").held_out
    ext = gf.GraphiteExtractor(weights=args.weights, radius_scales=tuple(args.radius_scales))
    common = dict(pairs_per_mesh=args.pairs_per_mesh, seed=0, noise_sigma=0.01, resample_target=True)
    print(f"held-out meshes ({len(held_out)}): {', '.join(p.stem for p in held_out)}")
    best, sweep = best_fpfh_radius(held_out, **common)
    for f, r in sweep.items():
        print(f"  FPFH radius {f:4.1f} voxels: success {r['success_rate']:.3f}  rot MAE {r['rot_mae']:.3f}")
    rows = {f"FPFH (best radius {best:.1f} v)": sweep[best],
            "Graphite": object_registration(held_out, features="graphite", extractor=ext, **common)}
    print("\nobjects, noise 0.01, resampled target, RANSAC + ICP")
    print(f"{'method':28s} {'rot MSE':>9s} {'rot RMSE':>9s} {'rot MAE':>9s} {'t RMSE':>8s} {'t MAE':>8s} {'success':>8s} "
          f"{'ADD-S ok':>8s} {'s/pair':>7s}")
    for name, r in rows.items():
        print(f"{name:28s} {r['rot_mse']:9.3f} {r['rot_rmse']:9.3f} {r['rot_mae']:9.3f} {r['trans_rmse']:8.4f} "
              f"{r['trans_mae']:8.4f} {r['success_rate']:8.3f} {r['adds_success_rate']:8.3f} {r['seconds_per_pair']:7.2f}")
    print("\nper mesh: share of poses with rotation error < 5 deg | ADD-S < 0.05")
    for mesh in sorted(next(iter(rows.values()))["per_mesh"]):
        cells = []
        for name, r in rows.items():
            errs = np.asarray(r["per_mesh"][mesh])
            cells.append(f"{name.split()[0]:8s} {np.mean(errs[:, 0] < 5):.2f} | {np.mean(errs[:, 1] < 0.05):.2f}")
        print(f"  {mesh:18s} " + "   ".join(cells))
    src, ref, gt = load_3dmatch_pair(data / "scans" / "3dmatch_pair")
    scans = {"FPFH": scan_descriptor_matching(src, ref, gt, features="fpfh"),
             "Graphite": scan_descriptor_matching(src, ref, gt, features="graphite", extractor=ext)}
    print("\n3DMatch pair, 2.5 cm, 5000 random seeds, nearest-neighbour matches, tau1 = 0.1 m")
    for name, r in scans.items():
        print(f"{name:10s} inlier ratio {r['inlier_ratio']:.4f}  matches {r['num_matches']}  describe {r['describe_seconds']:.2f} s")
    if args.json:
        Path(args.json).write_text(json.dumps({"objects": rows, "fpfh_sweep": {str(k): v for k, v in sweep.items()},
                                               "scans": scans}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
