"""``graphite bench``: the benchmark harness's command line, reached through the SDK's ``graphite`` command."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from graphite_features.errors import InvalidArgumentError

PARTS = ("objects", "scans", "speed")


def build_parser(prog: str = "graphite bench") -> argparse.ArgumentParser:
    """Options of ``graphite bench`` (exposed for tests and docs)."""
    p = argparse.ArgumentParser(prog=prog, description="benchmark Graphite against Open3D FPFH")
    p.add_argument("--data", required=True, help="the data folder (in this repository: ../shared/data)")
    p.add_argument("--quick", action="store_true", help="a small run (a few minutes) for CI")
    p.add_argument("--out", default="bench_results", help="output folder for benchmarks.md, results.json, speed.png")
    p.add_argument("--weights", default=None, help="weights file (default: bundled)")
    p.add_argument("--parts", nargs="+", choices=PARTS, default=list(PARTS))
    p.add_argument("-q", "--quiet", action="store_true")
    return p


def main(argv: list[str] | None = None, prog: str = "graphite bench") -> int:
    """Parse ``argv`` and run the chosen parts; returns the exit status."""
    from .suite import run_suite

    args = build_parser(prog).parse_args(argv)
    if not Path(args.data).is_dir():
        raise InvalidArgumentError(f"--data {args.data!r} is not a folder (it should hold meshes/ and scans/)")
    log = (lambda msg: None) if args.quiet else (lambda msg: print(msg, file=sys.stderr))
    run_suite(args.out, quick=args.quick, data=args.data, weights=args.weights, log=log, parts=tuple(args.parts))
    if not args.quiet:
        print(f"wrote {Path(args.out) / 'benchmarks.md'} and results.json")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
