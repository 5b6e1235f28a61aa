"""Spatial-consistency filtering of correspondences (second-order spatial compatibility, SC2-PCR).

Two correct correspondences (p_i, q_i) and (p_j, q_j) keep their distance under a rigid motion:
|‖p_i - p_j‖ - ‖q_i - q_j‖| is small. The filter counts, for each pair of correspondences, how many
others are compatible with both (the second-order measure of Chen et al., "SC2-PCR", CVPR 2022),
grows a small consensus set around each of a few well-supported seed correspondences, fits a rigid
pose to each set and keeps the correspondences the pose with the most inliers explains. Where
fragments overlap little, the correct pose has few correspondences but they agree with each other,
while a wrong pose that overlaps large planes can have the larger geometric overlap: counting
consistent correspondences is the score that tells them apart.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Correspondences the K x K compatibility is computed on at most; a larger set is subsampled
#: (seeded) to generate hypotheses, and every correspondence is still scored against them.
MAX_CORRESPONDENCES = 3000
#: Power iterations for leading eigenvectors (the SC2-PCR reference uses 10).
POWER_ITERATIONS = 10
#: Refinements of the best pose on its own inliers.
REFINE_ITERATIONS = 20


@dataclass(frozen=True)
class ConsistencyResult:
    """What :func:`consistent_correspondences` found.

    Attributes:
        transformation: (4, 4) float64 pose mapping source points onto target points.
        inliers: (K,) bool, the correspondences within ``distance`` under ``transformation``.
    """

    transformation: np.ndarray
    inliers: np.ndarray


def consistent_correspondences(source_points: np.ndarray, target_points: np.ndarray, distance: float, *,
                               seed_ratio: float = 0.2, first_set: int = 30, second_set: int = 20,
                               seed: int = 0) -> ConsistencyResult:
    """The pose best supported by mutually consistent correspondences, and its inliers.

    Args:
        source_points, target_points: (K, 3) float, the two ends of K correspondences (K >= 3),
            in the clouds' units.
        distance: compatibility and inlier distance d in the same units: two correspondences are
            compatible when their lengths differ by less than d, a correspondence is an inlier
            when the pose maps its source end within d of its target end.
        seed_ratio: at most this share of the correspondences seed a consensus set (local maxima
            of the first-order compatibility's leading eigenvector within d).
        first_set, second_set: sizes of the two consensus sets grown around each seed.
        seed: seeds the subsample taken when K exceeds :data:`MAX_CORRESPONDENCES`.

    Returns:
        :class:`ConsistencyResult`.
    """
    src = np.asarray(source_points, dtype=np.float64)
    tgt = np.asarray(target_points, dtype=np.float64)
    count = len(src)
    pool = np.arange(count)
    if count > MAX_CORRESPONDENCES:
        pool = np.sort(np.random.default_rng(seed).choice(count, MAX_CORRESPONDENCES, replace=False))
    poses = seed_hypotheses(src[pool], tgt[pool], distance, seed_ratio=seed_ratio, first_set=first_set, second_set=second_set)
    best = poses[int(np.argmax((pose_residuals(poses, src, tgt) < distance).sum(axis=1)))]
    best = refine_pose(best, src, tgt, distance)
    inliers = np.linalg.norm(src @ best[:3, :3].T + best[:3, 3] - tgt, axis=1) < distance
    return ConsistencyResult(best, inliers)


def seed_hypotheses(source_points: np.ndarray, target_points: np.ndarray, distance: float, *, seed_ratio: float = 0.2,
                    first_set: int = 30, second_set: int = 20) -> np.ndarray:
    """One pose per seed correspondence, fitted to the consensus set grown around it (SC2-PCR's hypotheses).

    Args:
        source_points, target_points: (K, 3) float, the two ends of K correspondences (K >= 1), every
            pair of them compared (K x K matrices: keep K to a few thousand).
        distance, seed_ratio, first_set, second_set: as :func:`consistent_correspondences`.

    Returns:
        (S, 4, 4) float64 poses mapping source points onto target points, S <= max(1, K * seed_ratio),
        the best-supported seed's first.
    """
    ps, qs = np.asarray(source_points).astype(np.float32), np.asarray(target_points).astype(np.float32)
    count = len(ps)
    src_dist = _pairwise(ps)
    cross = np.abs(src_dist - _pairwise(qs))
    d2 = np.float32(distance) ** 2
    soft = np.clip(1.0 - cross * cross / d2, 0.0, None)
    hard = (cross < distance).astype(np.float32)
    tight = (cross < distance / 2).astype(np.float32)
    seeds = _seed_correspondences(soft, src_dist, distance, max(1, int(count * seed_ratio)))
    second_order = (tight[seeds] @ tight) * hard[seeds]  # (S, K): correspondences compatible with seed and each
    return _seed_poses(seeds, second_order, cross, ps, qs, distance, min(first_set, count), min(second_set, count))


def pose_residuals(poses: np.ndarray, source_points: np.ndarray, target_points: np.ndarray) -> np.ndarray:
    """(P, K) distances between each pose's image of the K source points (K, 3) and their targets (K, 3)."""
    return np.linalg.norm(source_points @ poses[:, :3, :3].transpose(0, 2, 1) + poses[:, None, :3, 3] - target_points, axis=2)


def _pairwise(points: np.ndarray) -> np.ndarray:
    """(K, K) Euclidean distances of (K, 3) points."""
    sq = np.einsum("ij,ij->i", points, points)
    d = sq[:, None] + sq[None, :] - 2.0 * (points @ points.T)
    return np.sqrt(np.clip(d, 0.0, None, out=d), out=d)


def _leading_eigenvectors(matrices: np.ndarray) -> np.ndarray:
    """(..., K) leading eigenvectors of (..., K, K) non-negative symmetric matrices by power iteration."""
    v = np.ones(matrices.shape[:-1] + (1,), dtype=matrices.dtype)
    for _ in range(POWER_ITERATIONS):
        v = matrices @ v
        v /= np.linalg.norm(v, axis=-2, keepdims=True) + 1e-6
    return v[..., 0]


def _seed_correspondences(soft: np.ndarray, src_dist: np.ndarray, radius: float, count: int) -> np.ndarray:
    """Up to ``count`` indices: correspondences whose inlier confidence (leading eigenvector of the
    first-order compatibility) is the largest within ``radius`` of their source end, best first."""
    confidence = _leading_eigenvectors(soft)
    beaten = (confidence[None, :] > confidence[:, None]) & (src_dist < radius)
    local_max = np.flatnonzero(~beaten.any(axis=1))
    return local_max[np.argsort(-confidence[local_max], kind="stable")][:count]


def _seed_poses(seeds: np.ndarray, second_order: np.ndarray, cross: np.ndarray, ps: np.ndarray, qs: np.ndarray,
                distance: float, first_set: int, second_set: int) -> np.ndarray:
    """(S, 4, 4) poses, one per seed, fitted to the consensus set grown around it in two stages."""
    rows = np.arange(len(seeds))[:, None]
    others = second_order.copy()
    others[rows[:, 0], seeds] = np.inf  # the seed heads its own set
    first = np.argsort(-others, axis=1, kind="stable")[:, :first_set]  # (S, k1)
    local_cross = cross[first[:, :, None], first[:, None, :]]  # (S, k1, k1)
    local_hard = (local_cross < distance).astype(np.float32)
    support = (local_hard[:, :1, :] @ local_hard)[:, 0]  # (S, k1): compatible with the seed and with each
    support[:, 0] = np.inf
    pick = np.argsort(-support, axis=1, kind="stable")[:, :second_set]  # (S, k2) into first
    members = np.take_along_axis(first, pick, axis=1)
    member_cross = cross[members[:, :, None], members[:, None, :]]
    weight_matrix = np.clip(1.0 - member_cross ** 2 / np.float32(distance) ** 2, 0.0, None)
    idx = np.arange(members.shape[1])
    weight_matrix[:, idx, idx] = 0.0
    weights = _leading_eigenvectors(weight_matrix).astype(np.float64)
    return weighted_rigid_transforms(ps[members].astype(np.float64), qs[members].astype(np.float64), weights)


def weighted_rigid_transforms(source: np.ndarray, target: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Least-squares rigid poses (Kabsch with weights) mapping each source set onto its target set.

    Args:
        source, target: (B, n, 3) float64 point sets. weights: (B, n) non-negative; a set whose
            weights are all zero is fitted with equal weights.

    Returns:
        (B, 4, 4) float64 poses (rotation with determinant +1).
    """
    w = np.where(weights.sum(axis=1, keepdims=True) > 0, weights, 1.0)
    w = w / w.sum(axis=1, keepdims=True)
    src_c = np.einsum("bn,bnk->bk", w, source)
    tgt_c = np.einsum("bn,bnk->bk", w, target)
    cov = np.einsum("bn,bni,bnj->bij", w, source - src_c[:, None], target - tgt_c[:, None])
    u, _, vt = np.linalg.svd(cov)
    flip = np.sign(np.linalg.det(u @ vt))
    vt[:, 2] *= flip[:, None]
    rot = (u @ vt).transpose(0, 2, 1)
    poses = np.tile(np.eye(4), (len(source), 1, 1))
    poses[:, :3, :3] = rot
    poses[:, :3, 3] = tgt_c - np.einsum("bij,bj->bi", rot, src_c)
    return poses


def refine_pose(pose: np.ndarray, src: np.ndarray, tgt: np.ndarray, distance: float) -> np.ndarray:
    """Refit ``pose`` (4, 4) to its inliers among the correspondences ``src`` -> ``tgt`` (K, 3) (weights
    1 / (1 + (r / d)^2), r < d = ``distance``) until their count stops changing; fewer than 3 inliers: unchanged."""
    previous = -1
    for _ in range(REFINE_ITERATIONS):
        residual = np.linalg.norm(src @ pose[:3, :3].T + pose[:3, 3] - tgt, axis=1)
        inliers = residual < distance
        if inliers.sum() < 3 or inliers.sum() == previous:
            break
        previous = int(inliers.sum())
        weights = 1.0 / (1.0 + (residual[inliers] / distance) ** 2)
        pose = weighted_rigid_transforms(src[None, inliers], tgt[None, inliers], weights[None])[0]
    return pose
