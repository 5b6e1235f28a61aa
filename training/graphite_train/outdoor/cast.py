"""Laser rays cast into a static scene with Open3D's ``RaycastingScene`` (the indoor renderer's scene)."""

from __future__ import annotations

import numpy as np
import open3d.core as o3c

from ..scenes.render import DepthRenderer


class LaserRenderer(DepthRenderer):
    """Casts rays from one point in many directions into a mesh (metres)."""

    def cast(self, origin: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """First hits of rays from ``origin`` (3,) along unit ``directions`` (R, 3), both in the scene's frame.

        Returns:
            range (R,) float64 in metres (inf where nothing is hit), |cos| (R,) of the angle between
            the ray and the hit face's normal, and the hit face (R,) int64 (-1 where nothing is hit).
        """
        d = np.asarray(directions, dtype=np.float32)
        rays = np.concatenate([np.broadcast_to(np.asarray(origin, dtype=np.float32), d.shape), d], axis=1)
        hit = self.scene.cast_rays(o3c.Tensor(np.ascontiguousarray(rays)))
        t = hit["t_hit"].numpy().astype(np.float64)
        found = np.isfinite(t)
        cos = np.abs((hit["primitive_normals"].numpy() * d).sum(axis=1)).astype(np.float64)
        face = np.where(found, hit["primitive_ids"].numpy().astype(np.int64), -1)
        return t, np.where(found, cos, 0.0), face
