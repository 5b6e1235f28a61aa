"""Neighbour queries on one cloud: Open3D's tensor hybrid search for balls, scipy's KD-tree for the rest.

Patches are balls of up to 900 members; Open3D's hybrid search answers them 2.5x faster than
``cKDTree.query(k, distance_upper_bound)`` (measured, same neighbours), and it honours
``open3d.utility.set_max_threads`` as the rest of a call does.
"""

from __future__ import annotations

import threading

import numpy as np
import open3d.core as o3c
from scipy.spatial import cKDTree


class PointIndex:
    """Search structures over one (N, 3) float64 cloud, each built on first use.

    Several Python threads may query one index at once: each structure is built once, under a lock.

    Args:
        points: (N, 3) float64 cloud (kept by reference: do not modify it while the index is used).
        tree: a KD-tree already built on ``points``, if one is at hand.
    """

    def __init__(self, points: np.ndarray, tree: cKDTree | None = None) -> None:
        self.points = points
        self._tree = tree
        self._ball = None
        self._building = threading.Lock()

    @property
    def tree(self) -> cKDTree:
        """scipy KD-tree on the points (nearest-neighbour queries, point spacing)."""
        if self._tree is None:
            with self._building:
                if self._tree is None:
                    self._tree = cKDTree(self.points)
        return self._tree

    def _ball_index(self) -> o3c.nns.NearestNeighborSearch:
        """Open3D's hybrid-search index on the points; on the CPU it does not depend on the radius,
        so one serves every query."""
        if self._ball is None:
            with self._building:
                if self._ball is None:
                    index = o3c.nns.NearestNeighborSearch(o3c.Tensor(self.points))
                    index.hybrid_index()
                    self._ball = index
        return self._ball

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
        index, dist2, counts = self._ball_index().hybrid_search(o3c.Tensor(np.ascontiguousarray(queries)), float(radius), k)
        index, dist, counts = index.numpy(), dist2.numpy(), counts.numpy()
        # The answer's arrays are this call's own: they are turned into the result in place, in as
        # few passes as the (Q, k) blocks allow (a ball query of 900 points a seed is large).
        unused = np.arange(k)[None, :] >= counts.astype(np.int64)[:, None]
        np.maximum(dist, 0.0, out=dist)
        np.sqrt(dist, out=dist)
        np.copyto(dist, np.inf, where=unused)
        index = index.astype(np.int64)
        np.copyto(index, n, where=unused)
        return dist, index
