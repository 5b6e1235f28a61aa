"""``graphite train``: the trainer's command line, reached through the SDK's ``graphite`` command."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from graphite_features.errors import InvalidArgumentError


def build_parser(prog: str = "graphite train") -> argparse.ArgumentParser:
    """Options of ``graphite train`` (exposed for tests and docs)."""
    p = argparse.ArgumentParser(prog=prog, description="train GraphiteNet (stage 1 corners, stage 2 pose pairs) "
                                                       "and write a weights file")
    p.add_argument("-o", "--output", required=True, help="weights file to write (.pt)")
    p.add_argument("--stage", choices=("1", "2", "both"), default="both")
    p.add_argument("--mesh-dir", required=True, help="folder of stage-2 training meshes (in this repository: "
                                                     "../shared/data/meshes)")
    p.add_argument("--cache-dir", default=None, help="stage-1 data cache (default: beside the output)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quick", action="store_true", help="a few hundred steps on small data (smoke test)")
    p.add_argument("--resume", action="store_true", help="continue from the checkpoint beside the output")
    p.add_argument("--device", default="auto", help="auto (GPU when present), cpu or cuda")
    for name in ("stage1-steps", "stage2-steps", "stage1-corners", "stage2-pairs", "batch-size"):
        p.add_argument(f"--{name}", type=int, default=None)
    p.add_argument("-q", "--quiet", action="store_true")
    return p


def main(argv: list[str] | None = None, prog: str = "graphite train") -> int:
    """Parse ``argv`` and train; returns the exit status (errors propagate to the caller's handler)."""
    from .config import TrainConfig
    from .loop import train

    args = build_parser(prog).parse_args(argv)
    if not Path(args.mesh_dir).is_dir():
        raise InvalidArgumentError(f"--mesh-dir {args.mesh_dir!r} is not a folder of meshes")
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


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
