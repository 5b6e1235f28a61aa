"""``graphite bench``: the benchmark harness's command line, reached through the SDK's ``graphite`` command."""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from graphite_features.errors import InvalidArgumentError

from .threedmatch import FPFH_RADII

PARTS = ("objects", "scans", "speed", "3dmatch", "dragon", "eth", "reconstruct")
#: Harness tools with options of their own: ``graphite bench TOOL ...`` runs ``python -m graphite_bench.MODULE ...``.
TOOLS = {"recall": "seed_curve", "stages": "stage_recall", "speed": "speed", "detector": "detector", "heldout": "heldout",
         "fingerprint": "fingerprint", "many": "many", "match-speed": "match_speed", "adapt": "adaptation",
         "runtimes": "runtimes", "peers": "peers"}
#: Parts run when --parts is not given.
DEFAULT_PARTS = ("objects", "scans", "speed")


def build_parser(prog: str = "graphite bench") -> argparse.ArgumentParser:
    """Options of ``graphite bench`` (exposed for tests and docs)."""
    p = argparse.ArgumentParser(
        prog=prog, description="benchmark Graphite against Open3D FPFH: the suite (the parts below), or one tool with its own options: "
                               + ", ".join(f"'{prog} {tool} --help'" for tool in TOOLS))
    p.add_argument("--data", required=True, help="the data folder (in this repository: ../shared/data)")
    p.add_argument("--quick", action="store_true", help="a small run (a few minutes) for CI")
    p.add_argument("--out", default="bench_results", help="output folder for benchmarks.md, results.json, speed.png")
    p.add_argument("--weights", nargs="+", default=None, metavar="NAME_OR_FILE",
                   help="Graphite models: bundled names or weights files (default: the default model); several are compared "
                        "in one run (3dmatch, eth: side by side; the other parts: one section each)")
    p.add_argument("--parts", nargs="+", choices=PARTS, default=list(DEFAULT_PARTS),
                   help="sections to run (default: objects scans speed; 3dmatch, dragon and eth are the real-scan benchmarks; "
                        "reconstruct puts every scan of each validation scene in one frame)")
    p.add_argument("--patch-radius", type=float, default=None,
                   help="3dmatch: Graphite patch radius in metres (default: each model's own, in voxels of 2.5 cm)")
    p.add_argument("--scenes", nargs="+", default=None, metavar="NAME",
                   help="3dmatch, eth, reconstruct: scene folders under DATA/scans (default: every 3dmatch_* folder with both pair "
                        "lists; eth: every eth_* folder; reconstruct: both)")
    p.add_argument("--methods", nargs="+", default=None, metavar="M",
                   help="reconstruct: any of graphite fpfh open3d (default all three; open3d registers the pairs graphite tried, so it needs graphite)")
    p.add_argument("--sensor", choices=("given", "not-given", "both"), default=None,
                   help="3dmatch: tell both methods the sensor is at each fragment's origin, not, or both in turn (default both); "
                        "eth: given (default: at each scan's origin) or not-given")
    p.add_argument("--fpfh-radii", type=float, nargs="+", default=None, metavar="R",
                   help="3dmatch: FPFH radii swept, metres (default {})".format(" ".join(f"{r:.2f}" for r in FPFH_RADII)))
    p.add_argument("--radius-scales", nargs="+", default=None, metavar="S[,S...]",
                   help="3dmatch: patch radii of each --weights model, as comma-separated multiples of its radius, one "
                        "entry per model (e.g. --weights graphite-scans graphite-scans --radius-scales 1 1,0.75); default: one radius each")
    p.add_argument("--viewpoint", action="store_true", help="3dmatch: the same as --sensor given")
    p.add_argument("--sensor-position", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                   help="eth: where the sensor is in every scan's frame, when given (default 0 0 0; the ETH scans' laser "
                        "sits about 0.25 m above their origin: 0 0 0.25)")
    p.add_argument("--no-ransac", action="store_true", help="3dmatch: feature matching only (FMR, inlier ratio), no registration recall")
    p.add_argument("--ransac-mutual", action="store_true",
                   help="3dmatch: also register from the mutual matches, as register matches (an RR mutual column beside RR)")
    p.add_argument("--keypoints", type=int, default=None,
                   help="3dmatch, eth: random keypoints per fragment or scan (default 5000; eth --quick 1000)")
    p.add_argument("--max-pairs", type=int, default=None, metavar="N",
                   help="3dmatch, eth: score at most N pairs per list and scene, a seeded random subset (default: all)")
    p.add_argument("--voxel", type=float, default=None, metavar="M",
                   help="eth: the registration voxel in metres; every distance follows it (default 0.05; --quick 0.15)")
    p.add_argument("--fpfh-voxels", type=float, nargs="+", default=None, metavar="F",
                   help="eth: FPFH radii swept, in voxels (default 5 8 12; max_nn 100 at 5, growing with the radius squared)")
    p.add_argument("--plain-pairs", type=int, default=None, metavar="N",
                   help="eth: pairs per scene for Open3D's tutorial pipeline, a seeded subset (default 3; 0 skips it)")
    p.add_argument("--ransac-pairs", type=int, default=None, metavar="N",
                   help="3dmatch: registration recall on at most N of them per list and scene, another seeded subset (default: all)")
    p.add_argument("--without-cascade", action="store_true",
                   help="eth: also run each Graphite model with register's cascade off (RegistrationConfig(cascade=False)), beside it")
    p.add_argument("--cache", default=None, help="3dmatch/dragon/eth: descriptor cache folder (default: OUT/cache)")
    p.add_argument("--no-cache", action="store_true", help="3dmatch/dragon/eth: compute every descriptor afresh, store nothing")
    p.add_argument("--workers", type=int, default=2, help="3dmatch/dragon/eth/reconstruct: worker processes (default 2)")
    p.add_argument("-q", "--quiet", action="store_true")
    return p


def main(argv: list[str] | None = None, prog: str = "graphite bench") -> int:
    """Parse ``argv`` and run the chosen parts (or the tool named first); returns the exit status."""
    import importlib

    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] and argv[0] in TOOLS:
        return importlib.import_module(f"{__package__}.{TOOLS[argv[0]]}").main(argv[1:], prog=f"{prog} {argv[0]}") or 0
    from .suite import run_suite

    args = build_parser(prog).parse_args(argv)
    if not Path(args.data).is_dir():
        raise InvalidArgumentError(f"--data {args.data!r} is not a folder (it should hold meshes/ and scans/)")
    if (args.keypoints is not None and args.keypoints < 3) or args.workers < 1:
        raise InvalidArgumentError(f"--keypoints must be >= 3 and --workers >= 1, got {args.keypoints} and {args.workers}")
    if args.ransac_mutual and args.no_ransac:
        raise InvalidArgumentError("--ransac-mutual registers from the mutual matches; it cannot go with --no-ransac")
    if args.patch_radius is not None and not args.patch_radius > 0:
        raise InvalidArgumentError(f"--patch-radius must be > 0, got {args.patch_radius}")
    if args.fpfh_radii is not None and not all(r > 0 for r in args.fpfh_radii):
        raise InvalidArgumentError(f"--fpfh-radii must all be > 0, got {args.fpfh_radii}")
    scales = None if args.radius_scales is None else [parse_scales(text) for text in args.radius_scales]
    if scales is not None and len(scales) != len(args.weights or [None]):
        raise InvalidArgumentError(f"--radius-scales needs one entry per --weights model, got {len(scales)} for "
                                   f"{len(args.weights or [None])}")
    if "eth" in args.parts and args.sensor == "both":
        raise InvalidArgumentError("--parts eth runs one sensor condition: --sensor given or not-given")
    log = (lambda msg: None) if args.quiet else (lambda msg: print(msg, file=sys.stderr))
    cache = None if args.no_cache else (args.cache or "default")
    sensor = "given" if args.viewpoint else args.sensor
    eth_sensor = None if sensor == "not-given" else tuple(args.sensor_position or (0.0, 0.0, 0.0))
    run_suite(args.out, quick=args.quick, data=args.data, weights=args.weights, log=log, parts=tuple(args.parts),
              scan_options=dict(patch_radius=args.patch_radius, num_keypoints=args.keypoints or 5000, max_pairs=args.max_pairs,
                                ransac_pairs=args.ransac_pairs, scenes=args.scenes,
                                viewpoint={"given": True, "not-given": False, "both": "both", None: "both"}[sensor],
                                register=not args.no_ransac, ransac_mutual=args.ransac_mutual,
                                cache=cache, workers=args.workers,
                                progress=not args.quiet, **({} if args.fpfh_radii is None else {"fpfh_radii": tuple(args.fpfh_radii)}),
                                **({} if scales is None else {"radius_scales": scales})),
              reconstruct_options=dict(scenes=args.scenes, workers=args.workers, progress=not args.quiet,
                                       command=" ".join([prog, shlex.join(argv)]),
                                       **({} if args.methods is None else {"methods": tuple(args.methods)})),
              eth_options=dict(voxel=args.voxel, fpfh_radii_voxels=args.fpfh_voxels, num_keypoints=args.keypoints,
                               max_pairs=args.max_pairs, plain_pairs=args.plain_pairs, scenes=args.scenes, cache=cache,
                               workers=args.workers, progress=not args.quiet, viewpoint=eth_sensor,
                               without_cascade=args.without_cascade, command=" ".join([prog, shlex.join(argv)])))
    if not args.quiet:
        print(f"wrote {Path(args.out) / 'benchmarks.md'} and results.json")
    return 0


def parse_scales(text: str, option: str = "--radius-scales") -> tuple[float, ...]:
    """``"1,0.75"`` -> (1.0, 0.75); a bad number is an InvalidArgumentError naming ``option`` and the entry."""
    try:
        return tuple(float(x) for x in text.split(","))
    except ValueError:
        raise InvalidArgumentError(f"{option} takes comma-separated numbers, got {text!r}") from None


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
