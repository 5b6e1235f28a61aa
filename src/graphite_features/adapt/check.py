"""The label-free check: does the adapted model register the held-out scans better than the starting one?

Some of the user's scans are held out: no patch of theirs is trained on. After adaptation both
models run the same registration pass (:func:`~graphite_features.adapt.pseudo.registration_pass`)
over every scan. The reference pairs are the held-out pairs (pairs with at least one held-out
scan) that either model confirms, with that model's pose (a pair both confirm with poses that
disagree is dropped). On them each model's figures are those of the 3DMatch benchmark with the
reference poses standing in for the ground truth: the inlier ratio of its mutual matches (a
match is an inlier within ``4`` voxels, 0.1 m at 2.5 cm) and the share of pairs whose inlier
ratio reaches 5 % (feature-match recall). Beside them: how many held-out pairs it confirms.

The adapted model is kept when its inlier ratio is higher and its match recall is not lower
(:func:`improved`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from ..errors import InvalidArgumentError
from .pairs import Cloud
from .pseudo import Described, PoseGraph, mutual_matches

#: An inlier lies within this many voxels of its match under the reference pose (tau1 of 3DMatch at 2.5 cm).
INLIER_VOXELS = 4.0
#: A pair counts as matched when this share of its matches are inliers (tau2 of 3DMatch).
MATCHED_RATIO = 0.05
#: Fewest scans a run trains on besides the held-out ones (a confirmed registration needs a triangle).
MIN_TRAINING_SCANS = 3


def holdout_split(count: int, fraction: float, seed: int) -> np.ndarray:
    """(H,) sorted indices of the held-out scans: ``round(fraction * count)`` of them (at least 1), drawn with ``seed``.

    Raises:
        InvalidArgumentError: ``fraction`` outside (0, 0.5], or fewer than 3 scans left to train on.
    """
    if not 0 < fraction <= 0.5:
        raise InvalidArgumentError(f"holdout must lie in (0, 0.5] (the share of scans kept out of training), got {fraction}")
    held = max(1, int(round(fraction * count)))
    if count - held < MIN_TRAINING_SCANS:
        raise InvalidArgumentError(f"{count} scans with holdout={fraction:g} leave {count - held} to train on "
                                   f"({MIN_TRAINING_SCANS} needed); give more scans")
    return np.sort(np.random.default_rng([seed, 7]).choice(count, size=held, replace=False))


def reference_poses(graphs: Sequence[PoseGraph], heldout: Sequence[int], clouds: Sequence[Cloud], voxel: float
                    ) -> dict[tuple[int, int], np.ndarray]:
    """(i, j) -> (4, 4): the held-out pairs confirmed by any of ``graphs``, with the pose of the first that does.

    A pair confirmed by two graphs whose poses move scan j's points (root mean square, 200 of them)
    more than :data:`INLIER_VOXELS` apart is dropped: one of them is wrong and nothing tells which.
    """
    held = set(int(h) for h in heldout)
    refs: dict[tuple[int, int], np.ndarray] = {}
    dropped = set()
    for graph in graphs:
        for key in sorted(graph.confirmed):
            if not held & set(key) or key in dropped:
                continue
            T = graph.pose(*key)
            if key not in refs:
                refs[key] = T
                continue
            probe = clouds[key[1]].points[:: max(1, len(clouds[key[1]].points) // 200)]
            gap = probe @ (T[:3, :3] - refs[key][:3, :3]).T + (T[:3, 3] - refs[key][:3, 3])
            if np.sqrt((gap ** 2).sum(axis=1).mean()) > INLIER_VOXELS * voxel:
                dropped.add(key)
                del refs[key]
    return refs


@dataclass(frozen=True)
class CheckFigures:
    """One model's figures on the reference pairs.

    Attributes:
        confirmed: held-out pairs this model's pass confirms.
        pairs: reference pairs the figures are over.
        inlier_ratio: mean over the pairs of the share of mutual matches within
            :data:`INLIER_VOXELS` of their match under the reference pose.
        match_recall: share of the pairs whose inlier ratio is at least :data:`MATCHED_RATIO`.
    """

    confirmed: int
    pairs: int
    inlier_ratio: float
    match_recall: float

    def to_dict(self) -> dict:
        return asdict(self)


def figures(graph: PoseGraph, described: Described, clouds: Sequence[Cloud], refs: dict[tuple[int, int], np.ndarray],
            heldout: Sequence[int], voxel: float) -> CheckFigures:
    """A model's :class:`CheckFigures` from its pass (``graph``, ``described``) on the reference pairs ``refs``."""
    held = set(int(h) for h in heldout)
    ratios = []
    for (i, j), T in sorted(refs.items()):
        match = mutual_matches(described.descriptors[j], described.descriptors[i])
        if len(match) == 0:
            ratios.append(0.0)
            continue
        src = clouds[j].points[described.indices[j][match[:, 0]]]
        tgt = clouds[i].points[described.indices[i][match[:, 1]]]
        ratios.append(float((np.linalg.norm(src @ T[:3, :3].T + T[:3, 3] - tgt, axis=1) < INLIER_VOXELS * voxel).mean()))
    confirmed = sum(1 for key in graph.confirmed if held & set(key))
    if not ratios:
        return CheckFigures(confirmed, 0, 0.0, 0.0)
    ratios = np.asarray(ratios)
    return CheckFigures(confirmed, len(ratios), float(ratios.mean()), float((ratios >= MATCHED_RATIO).mean()))


def improved(before: CheckFigures, after: CheckFigures) -> bool:
    """The rule: the adapted model's inlier ratio is higher and its match recall not lower (and there are pairs to judge by)."""
    return after.pairs > 0 and after.inlier_ratio > before.inlier_ratio and after.match_recall >= before.match_recall
