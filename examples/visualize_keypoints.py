"""Draw a cloud's Graphite keypoints coloured by score into a picture (no window, works headless).

    python examples/visualize_keypoints.py CLOUD -o keypoints.png [--voxel-size 0.025] [--seeds 500]
    python examples/visualize_keypoints.py scan.ply -o kp.png --descriptors desc.png

The cloud is drawn in light grey, its keypoints on top, coloured by saliency score (colorbar
"score"; flat, non-salient patches score near 0, and the Graphite paper keeps S > 0.2).
``--descriptors`` also writes the picture of the descriptors mapped to colours by PCA (the first
three principal components as red, green, blue; one patch per point of the downsampled cloud up to
``--descriptor-points``). Needs matplotlib (``pip install "graphite-features[viz]"``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import open3d as o3d

import graphite_features as gf
from graphite_features import viz


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("cloud", help="cloud file (.ply, .pcd, .xyz, .xyzn, .xyzrgb, .pts, .npy)")
    parser.add_argument("-o", "--output", required=True, help="picture to write (.png, .pdf, .svg, ...)")
    parser.add_argument("--voxel-size", type=float, default=None, help="voxel-downsample the cloud first (cloud units)")
    parser.add_argument("--seeds", type=int, default=500, help="farthest-point patches to draw (default 500)")
    parser.add_argument("--radius", type=float, default=None, help="patch radius in the cloud's units (default: the model's)")
    parser.add_argument("--patch-size", type=int, default=None, help="points per patch (default: the model's)")
    parser.add_argument("--weights", help="a bundled model's name or a Graphite weights file (default: graphite-scans)")
    parser.add_argument("--view", choices=viz.VIEWS, default="auto", help="projection (default auto: top-down)")
    parser.add_argument("--descriptors", metavar="PNG", help="also draw the descriptors as PCA colours")
    parser.add_argument("--descriptor-points", type=int, default=4000,
                        help="patches described for --descriptors (default 4000)")
    args = parser.parse_args(argv)

    for picture in filter(None, (args.output, args.descriptors)):
        viz.check_image_path(picture)  # a bad suffix fails now, not after the network ran
    ps = gf.read_point_cloud(args.cloud)
    points = ps.points
    if args.voxel_size is not None:
        points = np.asarray(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)).voxel_down_sample(args.voxel_size).points)
    extractor = gf.GraphiteExtractor(weights=args.weights, patch_radius=args.radius, patch_size=args.patch_size)

    keypoints, descriptors, scores = extractor.compute(points, seeds=args.seeds)
    name = Path(args.cloud).name
    viz.plot_keypoints(points, keypoints, scores, args.output, view=args.view,
                       title=f"{name}: {len(keypoints)} Graphite keypoints coloured by score")
    print(f"{len(points)} points, {len(keypoints)} keypoints, scores {scores.min():.3f} .. {scores.max():.3f} "
          f"-> {args.output}")
    if args.descriptors:
        dense = extractor.compute(points, seeds=args.descriptor_points)
        viz.plot_descriptor_colors(points[dense.seeds], dense.descriptors, args.descriptors, view=args.view,
                                   title=f"{name}: descriptors as colours ({len(dense)} patches)")
        print(f"{len(dense)} descriptors -> {args.descriptors}")
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except gf.GraphiteError as exc:  # bad file, weights or option: one line, exit status 1
        sys.exit(f"visualize_keypoints.py: error: {exc}")
