"""Open3D's global-registration tutorial (FPFH + RANSAC + ICP), with FPFH swapped for Graphite.

This is the script from Open3D's "Global registration" tutorial, kept as users copy it:
voxel-downsample, estimate normals, compute features, ``registration_ransac_based_on_feature_matching``,
then point-to-plane ICP. Moving from FPFH to Graphite changes one line (plus the import):

.. code-block:: diff

     import open3d as o3d
    +import graphite_features as gf
     ...
     pcd_down.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=voxel_size * 2, max_nn=30))
    -pcd_fpfh = o3d.pipelines.registration.compute_fpfh_feature(pcd_down, o3d.geometry.KDTreeSearchParamHybrid(radius=voxel_size * 5, max_nn=100))
    +pcd_fpfh = gf.compute_graphite_feature(pcd_down, None)

Everything else (RANSAC, checkers, ICP) stays as it was: ``compute_graphite_feature`` returns an
Open3D ``Feature`` (32 numbers per point instead of FPFH's 33). ``search_param=None`` takes the patch
radius and size from the model itself (``graphite models`` prints them); an Open3D search parameter
would override them, and FPFH's radius is not the model's. The script passes an extractor built with
the voxel size, so the radius is exactly the model's radius in voxels, and describes scans in their
sensor's frame (as these 3DMatch fragments are) with the sensor at the origin (``--viewpoint``).
It keeps both lines so ``--features`` can pick either; ``--weights`` picks another model by name or file.

By default it registers the bundled real 3DMatch pair and compares with its ground truth:

    python examples/fpfh_to_graphite.py                    # Graphite, the default model
    python examples/fpfh_to_graphite.py --features fpfh    # the tutorial as it was
    python examples/fpfh_to_graphite.py --source a.ply --target b.ply --voxel-size 0.05

Graphite describes every point of the downsampled cloud here (as FPFH does), about 10 k points
per cloud at 2.5 cm: expect several seconds or more on a laptop CPU. ``graphite_features.register``
is the faster, repeatable route (farthest-point patches at the model's radii, seeded RANSAC).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import open3d as o3d

import graphite_features as gf
from graphite_features.demo import load_sample_pair
from graphite_features.metrics import registration_success, relative_pose_errors

reg = o3d.pipelines.registration


def preprocess_point_cloud(pcd, voxel_size, features="graphite", extractor=None, viewpoint=None):
    """Downsample, estimate normals and compute features, as in Open3D's tutorial."""
    pcd_down = pcd.voxel_down_sample(voxel_size)
    pcd_down.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=voxel_size * 2, max_nn=30))
    if features == "fpfh":
        pcd_fpfh = o3d.pipelines.registration.compute_fpfh_feature(pcd_down, o3d.geometry.KDTreeSearchParamHybrid(radius=voxel_size * 5, max_nn=100))
    else:  # the one line that replaces it (extractor=None: the default model, radius scaled by the point spacing)
        pcd_fpfh = gf.compute_graphite_feature(pcd_down, None, extractor=extractor, viewpoint=viewpoint)
    return pcd_down, pcd_fpfh


def execute_global_registration(source_down, target_down, source_fpfh, target_fpfh, voxel_size):
    """RANSAC on feature matches, the tutorial's settings."""
    distance_threshold = voxel_size * 1.5
    return reg.registration_ransac_based_on_feature_matching(
        source_down, target_down, source_fpfh, target_fpfh, True, distance_threshold,
        reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(distance_threshold)],
        reg.RANSACConvergenceCriteria(100000, 0.999))


def refine_registration(source_down, target_down, transformation, voxel_size):
    """Point-to-plane ICP from the RANSAC pose."""
    return reg.registration_icp(source_down, target_down, voxel_size * 0.4, transformation,
                                reg.TransformationEstimationPointToPlane())


def load_clouds(args):
    """(source, target, ground truth or None) as Open3D clouds."""
    if args.source:
        clouds = []
        for path in (args.source, args.target):
            ps = gf.read_point_cloud(path)  # fails loudly where o3d.io.read_point_cloud returns an empty cloud
            clouds.append(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(ps.points)))
        return clouds[0], clouds[1], None
    src, tgt, gt = load_sample_pair()
    to_pcd = lambda a: o3d.geometry.PointCloud(o3d.utility.Vector3dVector(a.astype(np.float64)))  # noqa: E731
    return to_pcd(src), to_pcd(tgt), gt


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--source", help="source cloud file (default: the bundled 3DMatch pair)")
    parser.add_argument("--target", help="target cloud file")
    parser.add_argument("--features", choices=("graphite", "fpfh"), default="graphite")
    parser.add_argument("--voxel-size", type=float, default=0.025, help="voxel in the clouds' units (default 0.025 m)")
    parser.add_argument("--weights", help="a bundled model's name or a Graphite weights file (default: graphite-scans)")
    parser.add_argument("--viewpoint", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                        help="sensor position in both clouds' coordinates (default: 0 0 0 for the bundled pair, none for files)")
    parser.add_argument("--seed", type=int, default=0, help="Open3D RNG seed (RANSAC runs on one thread to repeat)")
    args = parser.parse_args(argv)
    if bool(args.source) != bool(args.target):
        parser.error("give both --source and --target, or neither (the bundled pair)")

    # Open3D's RANSAC repeats for a seed only on one thread (Open3D issues #6169, #7475).
    o3d.utility.random.seed(args.seed)
    o3d.utility.set_max_threads(1)
    # the model's own patch radius in voxels of --voxel-size, and its own patch size
    extractor = gf.GraphiteExtractor(weights=args.weights, voxel_size=args.voxel_size) if args.features == "graphite" else None
    source, target, gt = load_clouds(args)
    viewpoint = args.viewpoint if args.viewpoint is not None or args.source else (0.0, 0.0, 0.0)

    t0 = time.perf_counter()
    source_down, source_fpfh = preprocess_point_cloud(source, args.voxel_size, args.features, extractor, viewpoint)
    target_down, target_fpfh = preprocess_point_cloud(target, args.voxel_size, args.features, extractor, viewpoint)
    t1 = time.perf_counter()
    ransac = execute_global_registration(source_down, target_down, source_fpfh, target_fpfh, args.voxel_size)
    result = refine_registration(source_down, target_down, ransac.transformation, args.voxel_size)
    t2 = time.perf_counter()

    print(f"{args.features}: {len(source_down.points)} / {len(target_down.points)} points, "
          f"{source_fpfh.dimension()}-d features in {t1 - t0:.2f} s, RANSAC + ICP in {t2 - t1:.2f} s")
    print("transformation (maps source into target):")
    print(np.array2string(result.transformation, precision=6, suppress_small=True))
    print(f"fitness {result.fitness:.4f}  inlier_rmse {result.inlier_rmse:.4f}")
    if gt is not None:
        rre, rte = relative_pose_errors(result.transformation, gt)
        ok = registration_success(result.transformation, gt)
        print(f"rotation error {rre:.2f} deg  translation error {rte:.3f} m  {'success' if ok else 'FAILED'} "
              "(3DMatch rule: < 15 deg and < 0.3 m)")
    return 0


if __name__ == "__main__":
    try:
        raise SystemExit(main())
    except gf.GraphiteError as exc:  # bad file, bad weights, bad option: one line, exit status 1
        raise SystemExit(f"fpfh_to_graphite.py: error: {exc}") from None
