"""Ideal depth images of a triangle mesh with Open3D's ``RaycastingScene`` (C++, multi-threaded)."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import open3d.core as o3c
import trimesh

from .camera import Intrinsics


class DepthRenderer:
    """Casts pinhole rays into one static mesh.

    Args:
        mesh: the scene (metres).
    """

    def __init__(self, mesh: trimesh.Trimesh) -> None:
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3c.Tensor(np.asarray(mesh.vertices, dtype=np.float32)),
                                 o3c.Tensor(np.asarray(mesh.faces, dtype=np.uint32)))

    def render(self, intrinsics: Intrinsics, extrinsic: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Depth and incidence of one view.

        Args:
            intrinsics: the camera; extrinsic: (4, 4) world-to-camera.

        Returns:
            depth (H, W) float32 z-depth in metres (0 where the ray hits nothing) and
            incidence (H, W) float32 |cos| of the angle between each ray and the surface normal.
        """
        rays = self.scene.create_rays_pinhole(o3c.Tensor(intrinsics.matrix), o3c.Tensor(extrinsic),
                                              intrinsics.width, intrinsics.height)
        hit = self.scene.cast_rays(rays)
        t = hit["t_hit"].numpy()
        d = rays.numpy()[..., 3:]
        # Pinhole rays are K^-1 (u, v, 1) rotated into the world, so their z component in the
        # camera frame is 1 and t_hit is the z-depth; the rotation keeps that true here.
        z_per_t = d @ extrinsic[2, :3]
        depth = np.where(np.isfinite(t), t * z_per_t, 0.0).astype(np.float32)
        n = hit["primitive_normals"].numpy()
        cos = np.abs((n * d).sum(axis=2)) / np.maximum(np.linalg.norm(d, axis=2), 1e-12)
        return depth, np.where(np.isfinite(t), cos, 0.0).astype(np.float32)

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Unsigned distance (m) from world points (N, 3) to the nearest surface."""
        return self.scene.compute_distance(o3c.Tensor(np.asarray(points, dtype=np.float32))).numpy()
