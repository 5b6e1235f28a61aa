"""Fusing depth frames into a fragment, as 3DMatch did: a TSDF volume, its surface points, 2.5 cm voxels.

3DMatch fused 50 depth frames per fragment into a TSDF and expressed the fragment in the frame
of a reference camera; here Open3D's tensor ``VoxelBlockGrid`` does the fusion (1 cm voxels) and
the first frame's camera is the fragment frame.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
import open3d.core as o3c

from graphite_features.io.conversion import estimate_normals

from .camera import Intrinsics

#: 3DMatch's voxel size for learned descriptors (m).
FRAGMENT_VOXEL = 0.025


def fuse_frames(depths: list[np.ndarray], extrinsics: np.ndarray, intrinsics: Intrinsics, *,
                tsdf_voxel: float = 0.01, trunc_voxels: float = 4.0, max_depth: float = 4.0,
                min_weight: float = 1.0) -> np.ndarray:
    """Surface points of the TSDF fusion of depth frames, in the first frame's camera coordinates.

    Args:
        depths: F depth images (H, W) float32 in metres, 0 for no return; a frame whose
            returns within ``max_depth`` touch no TSDF block adds nothing.
        extrinsics: (F, 4, 4) world-to-camera of each frame.
        intrinsics: the camera.
        tsdf_voxel: TSDF voxel size (m); trunc_voxels: truncation distance in voxels.
        max_depth: depths beyond this are ignored (m).
        min_weight: surface voxels need at least this integration weight (frames that saw them).

    Returns:
        (N, 3) float64 points (m) on the zero crossing of the fused TSDF.
    """
    grid = o3d.t.geometry.VoxelBlockGrid(attr_names=("tsdf", "weight"), attr_dtypes=(o3c.float32, o3c.float32),
                                         attr_channels=((1), (1)), voxel_size=tsdf_voxel, block_resolution=8,
                                         block_count=50_000, device=o3c.Device("CPU:0"))
    K = o3c.Tensor(intrinsics.matrix)
    to_first = np.linalg.inv(extrinsics[0])
    for depth, E in zip(depths, extrinsics):
        img = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(depth, dtype=np.float32)))
        Ek = o3c.Tensor(E @ to_first)  # first-camera frame -> this camera
        try:
            blocks = grid.compute_unique_block_coordinates(img, K, Ek, 1.0, max_depth, trunc_voxel_multiplier=trunc_voxels)
        except RuntimeError as e:  # Open3D refuses a frame whose few returns touch no block (a camera against furniture)
            if "No block is touched" not in str(e):
                raise
            continue
        grid.integrate(blocks, img, K, Ek, 1.0, max_depth, trunc_voxel_multiplier=trunc_voxels)
    try:
        pcd = grid.extract_point_cloud(weight_threshold=min_weight)
    except RuntimeError:  # Open3D raises instead of returning an empty cloud when no voxel qualifies
        return np.zeros((0, 3))
    return _sorted(pcd.point.positions.numpy().astype(np.float64))


def _sorted(points: np.ndarray) -> np.ndarray:
    """Points in lexicographic order: the parallel hash maps of the fusion and of the voxel grid
    return them in an order that can vary between runs."""
    return points[np.lexsort(points.T[::-1])]


def voxelise(points: np.ndarray, rng: np.random.Generator, voxel: float = FRAGMENT_VOXEL,
             normal_max_nn: int = 30) -> tuple[np.ndarray, np.ndarray]:
    """Keep one fused point per voxel, as the 2.5 cm 3DMatch fragments distributed with
    Predator/GeoTransformer do (MinkowskiEngine's ``sparse_quantize``: a member of each occupied
    voxel of a grid anchored at the origin, not the voxel's centroid), and estimate normals the way
    the extractor does for a bare cloud.

    Args:
        points: (N, 3) float64 fused points (m). rng: picks the member kept in each voxel.
        voxel: grid step (m). normal_max_nn: neighbours for the normals.

    Returns:
        points (M, 3) float64 and unit normals (M, 3) float64 (signs arbitrary).
    """
    order = rng.permutation(len(points))
    _, first = np.unique(np.floor(points[order] / voxel).astype(np.int64), axis=0, return_index=True)
    down = _sorted(points[order[first]])
    return down, estimate_normals(down, max_nn=normal_max_nn)
