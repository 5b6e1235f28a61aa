"""Open3D's global-registration tutorial pipeline: what FPFH users run today, as the reference row.

The tutorial (Open3D ``docs/jupyter/pipelines/global_registration.ipynb``) at voxel v: voxel
downsampling, normals within 2 v (30 neighbours), FPFH of every point within 5 v (100 neighbours),
``registration_ransac_based_on_feature_matching`` with ``mutual_filter=True``, inlier distance
1.5 v, edge-length (0.9) and distance (1.5 v) checkers, at most 100000 iterations at confidence
0.999, then point-to-plane ICP within 0.4 v (the SDK's ``refine_icp``: at most 50 iterations, where
the tutorial leaves Open3D's 30). Given a sensor position, the normals are flipped to
face it (``orient_normals_towards_camera_location``), the same information ``register`` gets.

Downsampling and normals are ``graphite_features.pipeline.prepare_cloud`` at the tutorial's
factors (the same Open3D calls), and the FPFH is :class:`~graphite_bench.register_stages.StageMethod`'s
whole-cloud FPFH at 5 v / 100, so a benchmark computes it once per cloud and shares it with the
``register(features="fpfh")`` row at those settings. RANSAC runs seeded on one thread
(``reproducible_open3d``), so poses repeat.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d

from graphite_features.config import RegistrationConfig
from graphite_features.io.conversion import PointSet, to_legacy_point_cloud
from graphite_features.pipeline import refine_icp, reproducible_open3d

from .register_stages import StageMethod, fpfh_config

reg = o3d.pipelines.registration

#: The tutorial's factors, in voxels.
FPFH_RADIUS_VOXELS = 5.0
FPFH_MAX_NN = 100
RANSAC_DISTANCE_VOXELS = 1.5
ICP_DISTANCE_VOXELS = 0.4
MAX_ITERATION = 100_000
CONFIDENCE = 0.999
EDGE_LENGTH = 0.9


def tutorial_fpfh(voxel: float, viewpoint=None, label: str = "open3d tutorial") -> StageMethod:
    """The tutorial's preparation and FPFH (normals 2 v / 30, FPFH 5 v / 100) as a cacheable method."""
    return StageMethod("fpfh", voxel, fpfh_config(FPFH_RADIUS_VOXELS, FPFH_MAX_NN, RegistrationConfig()), viewpoint, label)


def register_tutorial_described(source: PointSet, target: PointSet, source_fpfh: np.ndarray, target_fpfh: np.ndarray,
                                voxel: float, *, seed: int = 0) -> reg.RegistrationResult:
    """The tutorial's RANSAC and ICP on prepared clouds and their FPFH of every point ((N, 33) and (M, 33)).

    Returns:
        Open3D's ``RegistrationResult`` of the ICP (transformation maps source into target).
    """
    src, tgt = to_legacy_point_cloud(source.points, source.normals), to_legacy_point_cloud(target.points, target.normals)
    fs, ft = reg.Feature(), reg.Feature()
    fs.data, ft.data = np.asarray(source_fpfh, dtype=np.float64).T, np.asarray(target_fpfh, dtype=np.float64).T
    distance = RANSAC_DISTANCE_VOXELS * voxel
    with reproducible_open3d(seed):
        coarse = reg.registration_ransac_based_on_feature_matching(
            src, tgt, fs, ft, True, distance, reg.TransformationEstimationPointToPoint(False), 3,
            [reg.CorrespondenceCheckerBasedOnEdgeLength(EDGE_LENGTH), reg.CorrespondenceCheckerBasedOnDistance(distance)],
            reg.RANSACConvergenceCriteria(MAX_ITERATION, CONFIDENCE))
    return refine_icp(src, tgt, coarse.transformation, ICP_DISTANCE_VOXELS * voxel, seed=seed)


def register_tutorial(source: np.ndarray, target: np.ndarray, voxel: float, *, viewpoint=None, seed: int = 0) -> reg.RegistrationResult:
    """The whole tutorial pipeline on raw clouds (N, 3) and (M, 3), without a cache."""
    method = tutorial_fpfh(voxel, viewpoint)
    src, tgt = method.prepare(source), method.prepare(target)
    return register_tutorial_described(src, tgt, method.describe(source, np.arange(len(src.points))),
                                       method.describe(target, np.arange(len(tgt.points))), voxel, seed=seed)
