"""``register``'s first pass: few patches at one radius, a pose, and the rule that accepts it.

Most scan pairs register from a fraction of the patches ``register`` describes. The first pass
describes ``cascade_num_seeds`` of each cloud's seeds (a farthest-point pick among them) at the
model's first radius only, matches them, and fits the pose of the spatial-consistency filter
(:func:`~graphite_features.consistency.consistent_correspondences`). The pose is accepted, and
goes straight to ICP, only when its support (mutual matches within the consistency distance) is at
least ``cascade_support`` and, with both sensor positions known, it keeps to the space each sensor
saw through (:class:`~graphite_features.consensus.FreeSpace`). Otherwise ``register`` describes the
rest as it always does (every seed at every radius, reusing the first pass's descriptors) and runs
its full stages.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import RegistrationConfig
from .consensus import MAX_FREE_SPACE_VIOLATION, FreeSpace
from .consistency import consistent_correspondences
from .io.conversion import PointSet
from .matching import match
from .patches import farthest_point_seeds

#: Fewest mutual matches the first pass fits a pose from.
MIN_MATCHES = 3


@dataclass(frozen=True)
class FirstPass:
    """What the first pass found.

    Attributes:
        transformation: (4, 4) float64 pose mapping source into target (identity when no pose was fitted).
        support: mutual matches the pose brings within the consistency distance.
        matches: mutual matches of the first pass.
        accepted: the pose passed the rule and goes to ICP.
        reason: why it was not accepted ("" when it was).
    """

    transformation: np.ndarray
    support: int
    matches: int
    accepted: bool
    reason: str


def first_pass_positions(points: np.ndarray, seeds: np.ndarray, count: int) -> np.ndarray:
    """Positions (C,) into ``seeds`` of the first pass's patches: ``count`` farthest points among the seeds.

    Args:
        points: (N, 3) the prepared cloud; seeds: (S,) int indices into it, S > count.
    """
    return np.sort(farthest_point_seeds(points[seeds], count))


def join_radii(blocks: list[np.ndarray]) -> np.ndarray:
    """Unit descriptors of k radii, (S, D) each, side by side as the extractor joins them: (S, k D) float32, unit rows."""
    joined = np.concatenate(blocks, axis=1).astype(np.float32, copy=False)
    if len(blocks) > 1:
        joined /= np.float32(np.sqrt(len(blocks)))
    return joined


def describe_rest_of(extractor, cloud: PointSet, seeds: np.ndarray, first: np.ndarray, first_descriptors: np.ndarray, *,
                     viewpoint=None, progress=None) -> np.ndarray:
    """Every seed at every radius of ``extractor``, reusing the first pass's descriptors: what describing
    all ``seeds`` at once gives, bit for bit.

    One neighbour search per call: the seeds outside the first pass at every radius, then the first
    pass's seeds at the other radii.

    Args:
        extractor: the GraphiteExtractor ``register`` describes with (k = its ``radius_scales``).
        cloud: the prepared cloud; seeds: (S,) int indices into it.
        first: (C,) positions into ``seeds`` of the first pass (:func:`first_pass_positions`).
        first_descriptors: (C, D) float32 their descriptors at the first radius.
        viewpoint: the sensor (3,) or None, as the first pass described them.
        progress: optional ``progress(done, total)`` in patches of one radius (total S k).

    Returns:
        (S, k D) float32 unit rows, in seed order.
    """
    scales = extractor.options.radius_scales
    count, k, dim = len(seeds), len(scales), first_descriptors.shape[1]
    rest = np.setdiff1d(np.arange(count), first)
    total = count * k
    report = progress or (lambda done, total: None)
    blocks = np.empty((count, k * dim), dtype=np.float32)
    blocks[first, :dim] = first_descriptors
    blocks[rest] = extractor.describe(cloud, seeds[rest], keypoints=False, viewpoint=viewpoint, joined=False,
                                      progress=lambda done, _: report(len(first) + done, total)).descriptors
    if k > 1:
        blocks[first, dim:] = extractor.replace(radius_scales=scales[1:]).describe(
            cloud, seeds[first], keypoints=False, viewpoint=viewpoint, joined=False,
            progress=lambda done, _: report(len(first) + k * len(rest) + done, total)).descriptors
    return join_radii(np.split(blocks, k, axis=1))


def solve_first_pass(source: PointSet, target: PointSet, source_features, target_features, voxel: float,
               config: RegistrationConfig, *, sensors=(None, None), seed: int = 0) -> FirstPass:
    """Fit and judge the first pass's pose.

    Args:
        source, target: prepared clouds.
        source_features, target_features: ``(descriptors (C, D), point indices (C,))`` of the first pass.
        voxel: the registration's voxel; the consistency distance is ``config.consistency_distance_factor`` voxels.
        config: ``cascade_support`` is the support the pose needs.
        sensors: (source's, target's) sensor positions or None; with both, the free-space check runs.
        seed: seeds the consistency filter's subsample (large match sets only).
    """
    (desc_s, idx_s), (desc_t, idx_t) = source_features, target_features
    distance = config.consistency_distance_factor * voxel
    pairs = match(desc_s, desc_t, mutual=True) if min(len(desc_s), len(desc_t)) >= MIN_MATCHES else np.zeros((0, 2), np.int64)
    if len(pairs) < MIN_MATCHES:
        return FirstPass(np.eye(4), 0, len(pairs), False, f"{len(pairs)} mutual matches")
    src, tgt = source.points[idx_s[pairs[:, 0]]], target.points[idx_t[pairs[:, 1]]]
    found = consistent_correspondences(src, tgt, distance, seed=seed)
    pose, support = found.transformation, int(found.inliers.sum())
    if support < config.cascade_support:
        return FirstPass(pose, support, len(pairs), False, f"support {support} < {config.cascade_support}")
    if sensors[0] is not None and sensors[1] is not None:
        free = FreeSpace(source.points, sensors[0], target.points, sensors[1], cell=distance / 2, margin=distance)
        violation = free.violation(pose)
        if violation > MAX_FREE_SPACE_VIOLATION:
            return FirstPass(pose, support, len(pairs), False, f"free-space violation {violation:.2f}")
    return FirstPass(pose, support, len(pairs), True, "")
