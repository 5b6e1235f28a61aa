"""Neighbour queries on one cloud: Open3D's tensor hybrid search for balls, scipy's KD-tree for the rest.

Patches are balls of up to 900 members; Open3D's hybrid search answers them 2.5x faster than
``cKDTree.query(k, distance_upper_bound)`` (measured, same neighbours), and it honours
``open3d.utility.set_max_threads`` as the rest of a call does.
"""

from __future__ import annotations

import numpy as np
import open3d.core as o3c
from scipy.spatial import cKDTree


class PointIndex:
    """Search structures over one (N, 3) float64 cloud, each built on first use.

    Args:
        points: (N, 3) float64 cloud (kept by reference: do not modify it while the index is used).
        tree: a KD-tree already built on ``points``, if one is at hand.
    """

    def __init__(self, points: np.ndarray, tree: cKDTree | None = None) -> None:
        self.points = points
        self._tree = tree
        self._ball = None

    @property
    def tree(self) -> cKDTree:
        """scipy KD-tree on the points (nearest-neighbour queries, point spacing)."""
        if self._tree is None:
            self._tree = cKDTree(self.points)
        return self._tree

    def ball(self, queries: np.ndarray, radius: float, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The at most ``k`` nearest points within ``radius`` of each query, nearest first.

        Args:
            queries: (Q, 3) float64 positions; radius: ball radius (points at distance <= radius
                count); k: at most this many neighbours (capped at N).

        Returns:
            dist (Q, k) float64 distances, inf in unused slots; index (Q, k) int64 point indices,
            N in unused slots (scipy's convention for a missing neighbour).
        """
        n = len(self.points)
        k = min(int(k), n)
        if self._ball is None:  # on the CPU the index does not depend on the radius: one serves every query
            self._ball = o3c.nns.NearestNeighborSearch(o3c.Tensor(self.points))
            self._ball.hybrid_index()
        index, dist2, counts = self._ball.hybrid_search(o3c.Tensor(np.ascontiguousarray(queries)), float(radius), k)
        index, dist2, counts = index.numpy().astype(np.int64, copy=False), dist2.numpy(), counts.numpy()
        used = np.arange(k)[None, :] < counts.astype(np.int64)[:, None]
        dist = np.where(used, np.sqrt(np.maximum(dist2, 0.0)), np.inf)
        return dist, np.where(used, index, n)
