"""Put every scan in a folder into one frame with graphite_features.reconstruct, and print where each one went.

    python examples/reconstruct_folder.py DIR -o OUTDIR [--voxel-size 0.025] [--viewpoint 0 0 0] [--map]

The scans are the files in DIR that ``graphite_features.read_point_cloud`` reads, taken in natural
order of their names (``scan_2`` before ``scan_10``), which is their order of capture when they
were numbered as taken. Each is described once (the descriptors are kept in OUTDIR/cache, so a
second run reads them), candidate pairs are registered and checked, and the pose graph is solved.
OUTDIR/poses.json then holds one 4x4 pose per scan (mapping it into the frame of its component's
first scan) and its component; with --map, OUTDIR/map.ply and map.png show the largest component.

It prints one line per scan (component, and how far its sensor origin sits from the first scan's)
and the summary; the exit status is 0 when every scan joined one component, 3 when not.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

import numpy as np

import graphite_features as gf
from graphite_features.io.conversion import SUPPORTED_SUFFIXES


def natural_key(path: Path) -> list:
    """``scan_2`` before ``scan_10``: digits compare as numbers."""
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", path.name)]


def scan_files(folder: Path) -> list[Path]:
    """Cloud files directly inside ``folder``, in natural order of their names."""
    return sorted((p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in SUPPORTED_SUFFIXES), key=natural_key)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("folder", help="folder of scan files (DIR)")
    parser.add_argument("-o", "--output", required=True, help="output folder (OUTDIR): poses.json, report.json, the cache")
    parser.add_argument("--voxel-size", type=float, default=None, help="voxel in the scans' units (default: estimated)")
    parser.add_argument("--viewpoint", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                        help="sensor position in every scan's frame (0 0 0 for scans in their sensor's frame)")
    parser.add_argument("--features", choices=("graphite", "fpfh"), default="graphite")
    parser.add_argument("--weights", help="a bundled model's name or a weights file (default: graphite-scans; "
                                          "graphite-outdoor for outdoor laser scans)")
    parser.add_argument("--workers", type=int, default=None, help="worker processes (default: one per core)")
    parser.add_argument("--map", action="store_true", help="also write map.ply and map.png")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress bars, no per-scan lines")
    args = parser.parse_args(argv)

    folder = Path(args.folder)
    if not folder.is_dir():
        parser.error(f"{folder} is not a folder")
    files = scan_files(folder)
    if len(files) < 2:
        parser.error(f"need at least two scan files ({', '.join(SUPPORTED_SUFFIXES)}) in {folder}, found {len(files)}")
    features = "fpfh" if args.features == "fpfh" else (args.weights or "graphite")
    scene = gf.reconstruct([str(f) for f in files], args.voxel_size, viewpoint=args.viewpoint, features=features,
                           out_dir=args.output, workers=args.workers, write_map=args.map, progress=not args.quiet)
    if not args.quiet:
        for f, pose, comp in zip(files, scene.poses, scene.components):
            if pose is None:
                print(f"{f.name}: left out ({scene.errors[files.index(f)]})")
            else:
                print(f"{f.name}: component {comp}, origin at {np.array2string(pose[:3, 3], precision=3)}")
        print(scene.summary())
    print(f"wrote {Path(args.output) / 'poses.json'}" + (" and map.ply, map.png" if args.map else ""))
    return 0 if scene.connected else 3


if __name__ == "__main__":  # the guard the worker processes need
    try:
        sys.exit(main())
    except gf.GraphiteError as exc:  # bad scans or options: one line, exit status 1
        sys.exit(f"reconstruct_folder.py: error: {exc}")
