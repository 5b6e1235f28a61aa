"""The settings of :func:`~graphite_features.reconstruct`: which pairs it tries and which results it trusts.

Distances are in voxels of the reconstruction's ``voxel_size``, so the same settings serve a room
at 2.5 cm and a park at 5 cm. The verification thresholds were fixed from first principles and from
synthetic scans (``docs/reconstruct.md`` says how), never tuned on the validation scenes.
"""

from __future__ import annotations

import dataclasses
import numbers
from dataclasses import dataclass

from ..errors import InvalidArgumentError, check_positive, check_positive_int


@dataclass(frozen=True)
class ReconstructionConfig:
    """How :func:`~graphite_features.reconstruct` chooses, verifies and joins pairs.

    Attributes:
        top_k: each scan is paired with the ``top_k`` scans whose global signatures are most similar
            to its own (:func:`~graphite_features.multiway.signatures.candidate_pairs`).
        sequence_neighbours: each scan is also paired with the scans up to this many places after it
            in the input order (scans taken as a sequence overlap their neighbours); 0: none.
        words: visual words of the signatures' codebook (VLAD over the patch descriptors).
        signature_sample: descriptors per scan the codebook is fitted on (a seeded sample).
        join_rounds: when the verified graph has several components, rounds of extra pairs between
            them (the most similar pairs not yet tried) before giving up.
        join_pairs: pairs tried per component and other component in each joining round.
        min_support: a pairwise pose is kept only when at least this many mutual descriptor matches
            lie within ``support_voxels`` of each other under it.
        support_voxels: that inlier distance (4: the consistency distance of ``register``).
        min_overlap: ... and when at least this share of the smaller scan's points lies within one
            voxel of the other scan under it (ICP's fitness, taken on the side that overlaps less).
        max_free_space: ... and, where both sensor positions are known, when it puts at most this
            share of either scan in the space the other scan's sensor saw through
            (:class:`~graphite_features.consensus.FreeSpace`).
        loop_voxels: a triangle of three kept poses closes when its loop moves the points of each of
            its scans by at most this RMS distance; a triangle that does not close marks one of its
            edges as wrong (:func:`~graphite_features.multiway.verify.cycle_filter`).
        residual_voxels: after the pose graph is solved, an edge whose pose disagrees with the solved
            poses by more than this RMS distance over its source scan is dropped and the graph solved again.
        lone_ambiguity: a pose that closes no triangle (its scans share no third neighbour) stays
            only when its runner-up (the best other pose: RANSAC on the matches it leaves out, as
            a symmetric room or a repeated shelf offers) has at most this share of its support.
        bridge_support: two groups of scans joined only through one scan's registrations on either
            side, none of them a clear winner (as ``lone_ambiguity`` says), must be joined by at least
            this many matches in all, or they are kept apart (:func:`~graphite_features.multiway.verify.weak_joint`).
        information_voxels: correspondence distance of the edges' information matrices and of the
            pose graph's line process.
        edge_prune_threshold, preference_loop_closure: Open3D ``GlobalOptimizationOption``'s.
        refine: after the solve, refine every kept edge by point-to-plane ICP from the solved poses
            (multiway ICP), keep the refined pose where ICP fits at least as well as the edge's own,
            and solve again. Off by default: the edges are ICP-refined already, and on synthetic
            scenes it changed the solved poses by under 0.01 degrees at 10-30 s a scene.
    """

    top_k: int = 8
    sequence_neighbours: int = 2
    words: int = 16
    signature_sample: int = 256
    join_rounds: int = 2
    join_pairs: int = 3
    min_support: int = 8
    support_voxels: float = 4.0
    min_overlap: float = 0.05
    max_free_space: float = 0.1
    loop_voxels: float = 6.0
    residual_voxels: float = 6.0
    lone_ambiguity: float = 0.25
    bridge_support: int = 60
    information_voxels: float = 1.5
    edge_prune_threshold: float = 0.25
    preference_loop_closure: float = 1.0
    refine: bool = False

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name == "refine":
                if not isinstance(v, bool):
                    raise InvalidArgumentError(f"ReconstructionConfig.refine must be True or False, got {v!r}")
            elif f.name in ("sequence_neighbours", "join_rounds"):
                if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < 0:
                    raise InvalidArgumentError(f"ReconstructionConfig.{f.name} must be an integer >= 0, got {v!r}")
            elif isinstance(f.default, int):
                check_positive_int(f"ReconstructionConfig.{f.name}", v)
            else:
                check_positive(f"ReconstructionConfig.{f.name}", v)
        for name in ("min_overlap", "max_free_space", "edge_prune_threshold", "lone_ambiguity"):
            if not getattr(self, name) < 1:
                raise InvalidArgumentError(f"ReconstructionConfig.{name} must lie in (0, 1), got {getattr(self, name)}")
