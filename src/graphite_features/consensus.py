"""A pose from many candidate matches: seeded consensus hypotheses, truncated inlier counts, the sensors' free space.

Where two scans overlap little, the mutual nearest-neighbour matches hold too few correct ones for
any estimator; several candidates per descriptor (:func:`~graphite_features.matching.match_candidates`)
hold several times more, among many more wrong ones. :func:`consensus_pose` grows one hypothesis
around each of many seed correspondences (the second-order consensus sets of SC2-PCR, computed on
the best :data:`MAX_POOL` rows), scores every hypothesis by its inliers among all the candidates
(a truncated count: a correspondence counts once if the pose brings it within the distance, whatever
its error), refits the best few and keeps the one with the most inliers. When the sensor positions
are known, a hypothesis that puts many points of one scan in the space the other scan's sensor saw
through (:class:`FreeSpace`) is passed over: a wrong pose that slides one wall along another can
collect as many consistent matches as the right one, but it moves other surfaces into the room.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .consistency import pose_residuals, refine_pose, seed_hypotheses
from .errors import InvalidArgumentError, check_positive, check_transformation, check_viewpoint

#: Candidate rows the K x K compatibility is computed on at most (the first, i.e. best, ones);
#: every candidate is still counted when hypotheses are scored.
MAX_POOL = 3000
#: Share of the pool that may seed a hypothesis (local maxima of the inlier confidence).
SEED_RATIO = 0.2
#: Best-scoring distinct hypotheses refitted on their inliers and checked against the free space.
TOP_HYPOTHESES = 10
#: Two hypotheses are the same when they share more than this share of the smaller inlier set.
SAME_INLIERS = 0.5
#: A hypothesis that puts more than this share of either cloud in front of the other sensor's
#: surfaces is passed over (unless every hypothesis does).
MAX_FREE_SPACE_VIOLATION = 0.1


@dataclass(frozen=True)
class ConsensusResult:
    """What :func:`consensus_pose` found.

    Attributes:
        transformation: (4, 4) float64 pose mapping source points onto target points.
        inliers: (K,) bool, the candidates within ``distance`` under ``transformation``.
        support: ``inliers.sum()``.
    """

    transformation: np.ndarray
    inliers: np.ndarray
    support: int


class FreeSpace:
    """The space each of two scans' sensors saw through, to test poses against.

    A depth sensor at ``sensor`` that measured a surface point at range r in some direction saw
    empty space along that ray up to r. A cloud is binned by direction from its sensor into cells
    of about ``cell`` (in the cloud's units at its median range); a cell keeps its nearest range.
    A point of the other cloud, moved by a pose into this cloud's frame, violates the free space when
    it falls in a seen cell more than ``margin`` nearer the sensor than the cell's nearest point.

    Args:
        source, target: (N, 3) and (M, 3) float points of the two clouds, each in its own frame.
        source_sensor, target_sensor: (3,) sensor positions in those frames.
        cell: angular cell size expressed as an arc length at each cloud's median range.
        margin: how far in front of the seen surface a point must lie to count.

    Raises:
        InvalidArgumentError: clouds that are not finite non-empty (N, 3) arrays, sensors that are
            not three finite numbers, a cell or margin that is not positive.
    """

    def __init__(self, source: np.ndarray, source_sensor, target: np.ndarray, target_sensor, *, cell: float,
                 margin: float) -> None:
        self.source, self.target = _cloud(source, "source"), _cloud(target, "target")
        self.margin = check_positive("margin", margin)
        cell = check_positive("cell", cell)
        self._views = [_RangeImage(self.source, check_viewpoint(source_sensor, "source_sensor"), cell),
                       _RangeImage(self.target, check_viewpoint(target_sensor, "target_sensor"), cell)]

    def violation(self, pose: np.ndarray) -> float:
        """The larger of the two shares: source points moved by ``pose`` (4, 4) in front of the target's
        seen surfaces, and target points moved back by its inverse in front of the source's."""
        inverse = np.linalg.inv(pose)
        into_target = self.source @ pose[:3, :3].T + pose[:3, 3]
        into_source = self.target @ inverse[:3, :3].T + inverse[:3, 3]
        return max(self._views[1].in_front(into_target, self.margin), self._views[0].in_front(into_source, self.margin))


def _cloud(points, name: str) -> np.ndarray:
    cloud = np.asarray(points, dtype=np.float64)
    if cloud.ndim != 2 or cloud.shape[1:] != (3,) or len(cloud) == 0 or not np.isfinite(cloud).all():
        raise InvalidArgumentError(f"{name} must be a finite non-empty (N, 3) array, got shape {cloud.shape}")
    return cloud


class _RangeImage:
    """Nearest range per direction cell of a cloud seen from its sensor (a spherical depth image)."""

    def __init__(self, points: np.ndarray, sensor: np.ndarray, cell: float) -> None:
        self.sensor = sensor
        ranges = np.linalg.norm(points - sensor, axis=1)
        self.step = float(cell) / max(float(np.median(ranges)), 1e-12)  # radians
        cells = self._cells(points)
        self.cells, inverse = np.unique(cells, return_inverse=True)
        self.nearest = np.full(len(self.cells), np.inf)
        np.minimum.at(self.nearest, inverse, ranges)

    def _cells(self, points: np.ndarray) -> np.ndarray:
        v = points - self.sensor
        r = np.maximum(np.linalg.norm(v, axis=1), 1e-12)
        azimuth = np.floor((np.arctan2(v[:, 1], v[:, 0]) + np.pi) / self.step).astype(np.int64)
        elevation = np.floor((np.arcsin(np.clip(v[:, 2] / r, -1.0, 1.0)) + np.pi / 2) / self.step).astype(np.int64)
        return azimuth * (int(np.ceil(np.pi / self.step)) + 2) + elevation

    def in_front(self, points: np.ndarray, margin: float) -> float:
        """Share of ``points`` (this cloud's frame) that lie in a seen cell, more than ``margin`` nearer than its surface."""
        if len(points) == 0:
            return 0.0
        cells = self._cells(points)
        at = np.clip(np.searchsorted(self.cells, cells), 0, len(self.cells) - 1)
        seen = self.cells[at] == cells
        ranges = np.linalg.norm(points - self.sensor, axis=1)
        return float((seen & (ranges < self.nearest[at] - margin)).sum()) / len(points)


def consensus_pose(source_points: np.ndarray, target_points: np.ndarray, distance: float, *,
                   priors: np.ndarray | None = None, free_space: FreeSpace | None = None) -> ConsensusResult:
    """The pose with the most inliers among many candidate correspondences (best first).

    Args:
        source_points, target_points: (K, 3) float, the two ends of K >= 3 candidate
            correspondences, ordered best first (the first :data:`MAX_POOL` seed hypotheses).
        distance: compatibility and inlier distance d, in the points' units.
        priors: optional (P, 4, 4) poses (e.g. an earlier stage's) that compete with the hypotheses.
        free_space: optional :class:`FreeSpace` of the two clouds: hypotheses that violate it by more
            than :data:`MAX_FREE_SPACE_VIOLATION` are passed over unless all of them do.

    Returns:
        :class:`ConsensusResult`.

    Raises:
        InvalidArgumentError: ends that are not two finite (K, 3) arrays with K >= 3, a distance
            that is not positive, priors that are not (P, 4, 4).
    """
    src = np.asarray(source_points, dtype=np.float64)
    tgt = np.asarray(target_points, dtype=np.float64)
    if src.ndim != 2 or src.shape[1:] != (3,) or tgt.shape != src.shape or len(src) < 3:
        raise InvalidArgumentError(f"source_points and target_points must both be (K, 3) with K >= 3, got shapes "
                                   f"{src.shape} and {tgt.shape}")
    if not (np.isfinite(src).all() and np.isfinite(tgt).all()):
        raise InvalidArgumentError("source_points and target_points hold NaN or inf")
    distance = check_positive("distance", distance)
    if priors is not None:
        priors = check_transformation(priors, "priors", batched=True)
    pool = min(len(src), MAX_POOL)
    poses = seed_hypotheses(src[:pool], tgt[:pool], distance, seed_ratio=SEED_RATIO)
    if priors is not None:
        poses = np.concatenate([priors, poses])
    inliers = pose_residuals(poses, src, tgt) < distance
    chosen = _distinct_best(inliers, TOP_HYPOTHESES)
    refined = [refine_pose(poses[k], src, tgt, distance) for k in chosen]
    refined_inliers = [np.linalg.norm(src @ p[:3, :3].T + p[:3, 3] - tgt, axis=1) < distance for p in refined]
    counts = np.array([m.sum() for m in refined_inliers])
    order = np.argsort(-counts, kind="stable")
    best = int(order[0])
    if free_space is not None:  # the best-supported hypothesis that keeps to the free space (checked best first)
        best = next((int(k) for k in order if free_space.violation(refined[k]) <= MAX_FREE_SPACE_VIOLATION), best)
    return ConsensusResult(refined[best], refined_inliers[best], int(counts[best]))


def _distinct_best(inliers: np.ndarray, count: int) -> list[int]:
    """Up to ``count`` rows of the (P, K) inlier masks, most inliers first, none sharing more than
    :data:`SAME_INLIERS` of the smaller set with one taken before it."""
    sizes = inliers.sum(axis=1)
    taken: list[int] = []
    for k in np.argsort(-sizes, kind="stable"):
        if len(taken) == count:
            break
        shared = (inliers[taken] & inliers[k]).sum(axis=1) if taken else np.zeros(0)
        if not (shared > SAME_INLIERS * np.minimum(sizes[taken], sizes[k])).any():
            taken.append(int(k))
    return taken
