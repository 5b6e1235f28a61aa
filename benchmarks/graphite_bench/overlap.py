"""Where two scans overlap under the ground truth: the keypoints a feature-matching protocol can score.

A point of one scan is in the overlap when the ground-truth pose puts it within ``distance`` of
some point of the other scan; only there can a descriptor match be right. All distances are in
the clouds' units.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from graphite_features.errors import InvalidArgumentError, check_positive, check_transformation


def _points(x, name: str) -> np.ndarray:
    arr = np.asarray(x, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise InvalidArgumentError(f"{name} must have shape (N, 3), got {arr.shape}")
    return arr


def moved(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    """(N, 3) ``points`` mapped by the (4, 4) pose ``T``."""
    return points @ T[:3, :3].T + T[:3, 3]


def in_overlap(points, candidates, other, T_points_to_other, distance: float, other_tree: cKDTree | None = None) -> np.ndarray:
    """The candidates of ``points`` that the pose puts within ``distance`` of a point of ``other``.

    Args:
        points: (N, 3) the scan the candidates index.
        candidates: (K,) int indices into ``points``.
        other: (M, 3) the other scan.
        T_points_to_other: (4, 4) maps ``points`` into ``other``'s frame.
        distance: overlap distance (> 0).
        other_tree: a ``cKDTree`` of ``other`` to reuse (built when None).

    Returns:
        (K',) the candidates in the overlap, in their order.
    """
    pts, oth = _points(points, "points"), _points(other, "other")
    idx = np.asarray(candidates, dtype=np.int64)
    if idx.ndim != 1 or (len(idx) and (idx.min() < 0 or idx.max() >= len(pts))):
        raise InvalidArgumentError(f"candidates must be 1-D indices into the {len(pts)} points")
    T = check_transformation(T_points_to_other, "T_points_to_other")
    check_positive("distance", distance)
    tree = other_tree if other_tree is not None else cKDTree(oth)
    d, _ = tree.query(moved(pts[idx], T), k=1, distance_upper_bound=distance)
    return idx[d < distance]


def overlap_keypoints(src_points, src_candidates, tgt_points, tgt_candidates, T_gt, distance: float) -> tuple[np.ndarray, np.ndarray]:
    """Both sides' candidates in the pair's overlap: ``(source indices, target indices)``.

    ``T_gt`` (4, 4) maps the source into the target; the target's candidates are tested under its inverse.
    """
    T = check_transformation(T_gt, "T_gt")
    src = in_overlap(src_points, src_candidates, tgt_points, T, distance)
    tgt = in_overlap(tgt_points, tgt_candidates, src_points, np.linalg.inv(T), distance)
    return src, tgt


def overlap_share(src_points, tgt_points, T_gt, distance: float) -> float:
    """Share of the source's points in the overlap (the pair's overlap ratio, source side)."""
    src = _points(src_points, "src_points")
    return float(len(in_overlap(src, np.arange(len(src)), tgt_points, T_gt, distance)) / max(len(src), 1))


def keypoint_ceiling(src_kp, tgt_kp, T_gt, tau1: float) -> float:
    """The inlier ratio of a perfect descriptor: the share of source keypoints (S, 3) with a target
    keypoint (T, 3) within ``tau1`` of their ground-truth image (0.0 without keypoints).

    Random keypoints on both scans rarely coincide, so no descriptor can beat it; it says how much of
    an inlier ratio the keypoint draw leaves to find.
    """
    src, tgt = _points(src_kp, "src_kp"), _points(tgt_kp, "tgt_kp")
    if not len(src) or not len(tgt):
        return 0.0
    T = check_transformation(T_gt, "T_gt")
    d, _ = cKDTree(tgt).query(moved(src, T), k=1, distance_upper_bound=check_positive("tau1", tau1))
    return float(np.mean(d < tau1))
