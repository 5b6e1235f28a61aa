"""The ``graphite`` command line: describe, register, demo, train, bench, dump-config."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from . import __version__
from .errors import GraphiteError


def _cmd_describe(args) -> int:
    from .extractor import GraphiteExtractor

    ext = GraphiteExtractor(weights=args.weights, patch_radius=args.radius, patch_size=args.patch_size, seed=args.seed)
    seeds = args.seeds
    if args.seeds_file:
        seeds = np.loadtxt(args.seeds_file, dtype=np.int64, ndmin=1)
    t0 = time.perf_counter()
    out = ext.compute(args.cloud, seeds=seeds)
    elapsed = time.perf_counter() - t0
    np.savez(args.output, keypoints=out.keypoints, descriptors=out.descriptors, scores=out.scores,
             seeds=out.seeds, keypoint_indices=out.keypoint_indices)
    if not args.quiet:
        print(f"described {len(out)} patches in {elapsed:.2f} s -> {args.output}")
    return 0


def _cmd_register(args) -> int:
    from .registration import register

    t0 = time.perf_counter()
    result = register(args.source, args.target, voxel_size=args.voxel_size, features=args.features,
                      icp=not args.no_icp, seed=args.seed)
    elapsed = time.perf_counter() - t0
    T = np.asarray(result.transformation)
    if args.output:
        np.savetxt(args.output, T)
    if args.json:
        print(json.dumps({"transformation": T.tolist(), "fitness": result.fitness,
                          "inlier_rmse": result.inlier_rmse, "seconds": elapsed}))
    elif not args.quiet:
        print(np.array2string(T, precision=6, suppress_small=True))
        print(f"fitness {result.fitness:.4f}  inlier_rmse {result.inlier_rmse:.4f}  time {elapsed:.2f} s")
    return 0


def _cmd_demo(args) -> int:
    from .demo import run_demo

    return run_demo(out_dir=args.out, quiet=args.quiet, features=args.features)


def _cmd_train(args) -> int:
    from .training.loop import TrainConfig, train

    changes = {"stage": args.stage, "seed": args.seed}
    for name in ("stage1_steps", "stage2_steps", "stage1_corners", "stage2_pairs", "batch_size"):
        if getattr(args, name) is not None:
            changes[name] = getattr(args, name)
    cfg = TrainConfig.quick(**changes) if args.quick else TrainConfig(**changes)
    history = train(args.output, cfg, mesh_dir=args.mesh_dir, cache_dir=args.cache_dir, device=args.device,
                    resume=args.resume, progress=not args.quiet)
    if not args.quiet:
        print(f"wrote {args.output}  ({', '.join(f'{k} {v:.0f} s' for k, v in history['seconds'].items())})")
    return 0


def _cmd_dump_config(args) -> int:
    from .config import GraphiteConfig

    print(json.dumps(dataclasses.asdict(GraphiteConfig()), indent=2))
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``graphite`` (exposed for tests and docs)."""
    parser = argparse.ArgumentParser(prog="graphite", description="Graphite keypoints, descriptors and registration.")
    parser.add_argument("--version", action="version", version=f"graphite_features {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("describe", help="keypoints, descriptors and scores of a cloud, saved as .npz")
    p.add_argument("cloud", help="point cloud file (.ply, .pcd, .xyz, .npy)")
    p.add_argument("-o", "--output", required=True, help="output .npz")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--seeds", type=int, default=None, help="number of farthest-point seeds (default 5000)")
    g.add_argument("--seeds-file", help="text file of seed indices, one per line")
    p.add_argument("--radius", type=float, default=0.15, help="patch radius in the cloud's units (default 0.15)")
    p.add_argument("--patch-size", type=int, default=225, help="points per patch (default 225)")
    p.add_argument("--weights", default=None, help="weights file (default: bundled)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("-q", "--quiet", action="store_true")
    p.set_defaults(func=_cmd_describe)

    p = sub.add_parser("register", help="register SRC onto TGT; prints the 4x4 transformation")
    p.add_argument("source")
    p.add_argument("target")
    p.add_argument("--voxel-size", type=float, default=None, help="voxel in the clouds' units (default: estimated)")
    p.add_argument("--features", choices=("graphite", "fpfh"), default="graphite")
    p.add_argument("--no-icp", action="store_true", help="skip the ICP refinement")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("-o", "--output", help="write the 4x4 transformation to this text file")
    p.add_argument("--json", action="store_true", help="print a JSON object instead of text")
    p.add_argument("-q", "--quiet", action="store_true")
    p.set_defaults(func=_cmd_register)

    p = sub.add_parser("demo", help="register the bundled real scan pair and compare with ground truth")
    p.add_argument("--out", default="graphite_demo", help="output folder for the pictures (default graphite_demo)")
    p.add_argument("--features", choices=("graphite", "fpfh", "both"), default="both")
    p.add_argument("-q", "--quiet", action="store_true")
    p.set_defaults(func=_cmd_demo)

    p = sub.add_parser("train", help="train GraphiteNet (stage 1 corners, stage 2 pose pairs) and write weights")
    p.add_argument("-o", "--output", required=True, help="weights file to write (.pt)")
    p.add_argument("--stage", choices=("1", "2", "both"), default="both")
    p.add_argument("--mesh-dir", default="../shared/data/meshes", help="stage-2 meshes (default ../shared/data/meshes)")
    p.add_argument("--cache-dir", default=None, help="stage-1 data cache (default: beside the output)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quick", action="store_true", help="a few hundred steps on small data (smoke test)")
    p.add_argument("--resume", action="store_true", help="continue from the checkpoint beside the output")
    p.add_argument("--device", default="auto", help="auto (GPU when present), cpu or cuda")
    for name in ("stage1-steps", "stage2-steps", "stage1-corners", "stage2-pairs", "batch-size"):
        p.add_argument(f"--{name}", type=int, default=None)
    p.add_argument("-q", "--quiet", action="store_true")
    p.set_defaults(func=_cmd_train)

    p = sub.add_parser("dump-config", help="print the default configuration as JSON")
    p.set_defaults(func=_cmd_dump_config)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``graphite`` console script; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except (GraphiteError, FileNotFoundError) as exc:
        print(f"graphite {args.command}: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
