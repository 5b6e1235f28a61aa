"""Describe every point-cloud file in a folder with Graphite and write one .npz per file.

    python examples/describe_folder.py DIR -o OUTDIR [--voxel-size 0.025] [--seeds 5000]

Every file in DIR with a suffix ``graphite_features.read_point_cloud`` reads (.ply, .pcd, .xyz, .npy,
meshes, ...) becomes
``OUTDIR/<name>.npz`` (``<name>`` is the file name without its suffix; the full file name when two
files share one) holding

    keypoints         (S, 3)  float64  keypoint of every patch, in the file's units
    descriptors       (S, 32) float32  unit-norm descriptors
    scores            (S,)    float32  saliency in [0, 1]
    seeds             (S,)    int64    seed index of every patch into ``points``
    keypoint_indices  (S,)    int64    index of every keypoint into ``points``
    points            (N, 3)  float64  the cloud that was described (downsampled with --voxel-size)

The extractor is built once and reused for every file; each file's patches go through the
network in batches of ``--batch-size`` (memory stays bounded on large scans). A file that cannot
be read is reported on stderr and skipped; the exit status is then 1.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import open3d as o3d
from tqdm import tqdm

import graphite_features as gf
from graphite_features.config import CPU_BATCH_SIZE, GPU_BATCH_SIZE
from graphite_features.io.conversion import SUPPORTED_SUFFIXES


def cloud_files(folder: Path) -> list[Path]:
    """Cloud files directly inside ``folder``, sorted by name."""
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in SUPPORTED_SUFFIXES)


def output_names(files: list[Path]) -> dict[Path, str]:
    """``stem.npz`` per file, or ``name.npz`` where two files share a stem."""
    stems = Counter(p.stem for p in files)
    return {p: (p.stem if stems[p.stem] == 1 else p.name) + ".npz" for p in files}


def load_points(path: Path, voxel_size: float | None) -> np.ndarray:
    """(N, 3) points, or (N, 6) with the file's normals when not downsampled."""
    ps = gf.read_point_cloud(path)
    if voxel_size is None:
        return ps.points if ps.normals is None else np.hstack([ps.points, ps.normals])
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(ps.points)).voxel_down_sample(voxel_size)
    return np.asarray(pcd.points)  # normals are estimated again on the downsampled cloud


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("folder", help="folder of cloud files (DIR)")
    parser.add_argument("-o", "--output", required=True, help="folder for the .npz files (OUTDIR, created)")
    parser.add_argument("--voxel-size", type=float, default=None, help="voxel-downsample each cloud first (cloud units)")
    parser.add_argument("--seeds", type=int, default=5000, help="farthest-point patches per cloud (default 5000)")
    parser.add_argument("--radius", type=float, default=None, help="patch radius in the clouds' units (default: the model's)")
    parser.add_argument("--patch-size", type=int, default=None, help="points per patch (default: the model's)")
    parser.add_argument("--batch-size", type=int, default=None,
                        help=f"patches per forward pass (default: {CPU_BATCH_SIZE} on the CPU, {GPU_BATCH_SIZE} on a GPU)")
    parser.add_argument("--weights", help="a bundled model's name or a Graphite weights file (default: graphite-scans)")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress bar, no summary")
    args = parser.parse_args(argv)

    folder = Path(args.folder)
    if not folder.is_dir():
        parser.error(f"{folder} is not a folder")
    if args.voxel_size is not None and not args.voxel_size > 0:
        parser.error(f"--voxel-size must be > 0, got {args.voxel_size}")
    files = cloud_files(folder)
    if not files:
        parser.error(f"no cloud files ({', '.join(SUPPORTED_SUFFIXES)}) in {folder}")
    out_dir = Path(args.output)
    out_dir.mkdir(parents=True, exist_ok=True)
    extractor = gf.GraphiteExtractor(weights=args.weights, patch_radius=args.radius, patch_size=args.patch_size,
                                     batch_size=args.batch_size, num_seeds=args.seeds)

    failed = 0
    t0 = time.perf_counter()
    for path, name in tqdm(output_names(files).items(), desc="describing", unit="file", disable=args.quiet or None):
        try:
            points = load_points(path, args.voxel_size)
            out = extractor.compute(points)
        except gf.GraphiteError as exc:
            tqdm.write(f"describe_folder.py: skipped {path.name}: {exc}", file=sys.stderr)
            failed += 1
            continue
        np.savez(out_dir / name, keypoints=out.keypoints, descriptors=out.descriptors, scores=out.scores,
                 seeds=out.seeds, keypoint_indices=out.keypoint_indices, points=points[:, :3])
        if not args.quiet:
            tqdm.write(f"{path.name}: {len(points)} points, {len(out)} patches -> {out_dir / name}")
    if not args.quiet:
        print(f"described {len(files) - failed} of {len(files)} files in {time.perf_counter() - t0:.1f} s")
    return 1 if failed else 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except gf.GraphiteError as exc:  # bad weights or options: one line, exit status 1
        sys.exit(f"describe_folder.py: error: {exc}")
