"""Register two scans read from files and print the transformation and its fitness.

    python examples/register_files.py SRC TGT [--voxel-size 0.025] [--features graphite|fpfh]
    python examples/register_files.py ../shared/data/scans/3dmatch_pair/src.npy \\
        ../shared/data/scans/3dmatch_pair/ref.npy --gt ../shared/data/scans/3dmatch_pair/gt.npy

SRC and TGT can be .ply, .pcd, .xyz, .xyzn, .xyzrgb, .pts or .npy ((N, 3) or (N, 6) with
normals). The printed 4x4 matrix maps SRC into TGT's frame; ``-o T.txt`` also writes it with
``numpy.savetxt``. ``--gt`` (a 4x4 .npy or text file) adds rotation / translation errors.

Fitness is the share of downsampled source points that land within one voxel of the target
after registration; a failed registration comes back as the identity with fitness 0 (and a
warning), and the script then exits with status 3. Results repeat for a given ``--seed``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

import graphite_features as gf
from graphite_features.errors import check_transformation
from graphite_features.metrics import relative_pose_errors
from graphite_features.registration import estimate_voxel_size


def load_matrix(path: str) -> np.ndarray:
    """A 4x4 matrix from .npy or a whitespace-separated text file."""
    return check_transformation(np.load(path) if path.endswith(".npy") else np.loadtxt(path), repr(path))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("source", help="source cloud file (SRC)")
    parser.add_argument("target", help="target cloud file (TGT)")
    parser.add_argument("--voxel-size", type=float, default=None,
                        help="voxel in the clouds' units (default: estimated from the point spacing)")
    parser.add_argument("--features", choices=("graphite", "fpfh"), default="graphite")
    parser.add_argument("--weights", help="a bundled model's name or a Graphite weights file (default: graphite-scans)")
    parser.add_argument("--num-seeds", type=int, default=None,
                        help=f"patches per cloud (default {gf.RegistrationConfig.graphite_num_seeds} Graphite, "
                             f"{gf.RegistrationConfig.num_seeds} FPFH)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--gt", help="ground-truth 4x4 (maps SRC into TGT) to report the errors against")
    parser.add_argument("-o", "--output", help="write the 4x4 transformation to this text file")
    args = parser.parse_args(argv)

    source = gf.read_point_cloud(args.source)  # raises InvalidPointCloudError on a missing / empty file
    target = gf.read_point_cloud(args.target)
    gt = load_matrix(args.gt) if args.gt else None
    voxel = args.voxel_size or estimate_voxel_size(source.points)

    t0 = time.perf_counter()
    config = gf.RegistrationConfig() if args.num_seeds is None else gf.RegistrationConfig(
        num_seeds=args.num_seeds, graphite_num_seeds=args.num_seeds)
    features = (args.weights or "graphite") if args.features == "graphite" else "fpfh"
    result = gf.register(source, target, voxel_size=voxel, features=features, seed=args.seed, config=config)
    seconds = time.perf_counter() - t0

    T = np.asarray(result.transformation)
    print(f"{Path(args.source).name} ({len(source.points)} points) -> {Path(args.target).name} "
          f"({len(target.points)} points), {args.features}, voxel {voxel:.4g}")
    print("transformation:")
    print(np.array2string(T, precision=6, suppress_small=True))
    print(f"fitness {result.fitness:.4f}  inlier_rmse {result.inlier_rmse:.4f}  "
          f"correspondences {len(result.correspondence_set)}  time {seconds:.2f} s")
    if gt is not None:
        rre, rte = relative_pose_errors(T, gt)
        print(f"rotation error {rre:.2f} deg  translation error {rte:.4f}")
    if args.output:
        np.savetxt(args.output, T)
        print(f"wrote {args.output}")
    return 0 if result.fitness > 0 else 3


if __name__ == "__main__":
    try:
        sys.exit(main())
    except (gf.GraphiteError, OSError) as exc:  # bad file, bad weights, bad option: one line, exit status 1
        sys.exit(f"register_files.py: error: {exc}")
