"""Matched patch pairs as padded arrays: the training data of adaptation, from views and from pseudo-poses alike.

Patches go through the inference path (:func:`~graphite_features.patches.gather_patches`,
:func:`~graphite_features.patches.canonical_node_features`), so the network is trained on the
inputs it later describes. Dimension letters: S pairs, P members per patch (the model's patch size).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
from scipy.spatial import cKDTree

from ..neighbours import PointIndex
from ..network import GraphConfig
from ..patches import canonical_node_features, gather_patches


@dataclass
class PatchArrays:
    """S padded patches of one cloud.

    Attributes:
        feats: (S, P, 6) float32 canonical node features (zeros in masked slots).
        mask: (S, P) bool validity.
        index: (S, P) int64 member indices into the cloud the patches were cut from.
        frames: (S, 3, 3) float64 local reference frames (columns x, y, z in the cloud's frame).
    """

    feats: np.ndarray
    mask: np.ndarray
    index: np.ndarray
    frames: np.ndarray


def cut_patches(points: np.ndarray, normals: np.ndarray, seeds: np.ndarray, radius: float, num_points: int,
                tree: cKDTree | PointIndex | None = None, *, frame: str = "shot", sensor: np.ndarray | None = None,
                sampling: str = "nearest", width: int | None = None) -> PatchArrays:
    """Patches around ``seeds`` of a cloud (N, 3) with unit normals (N, 3).

    Args:
        points, normals: (N, 3) float64 cloud and unit normals; seeds: (S,) int indices.
        radius: patch radius (cloud units); num_points: members per patch.
        tree: a KD-tree or a :class:`~graphite_features.neighbours.PointIndex` on ``points``, if at hand.
        frame, sampling: the network's :class:`~graphite_features.network.GraphConfig` rules.
        sensor: (3,) where the cloud was seen from, in its coordinates: ``"toldi"`` and ``"axial"``
            frames face it (as the extractor's ``viewpoint``); ``"shot"`` frames ignore it.
        width: pad (or trim) the patches to this many slots; None: the widest patch's count.
    """
    search = tree if tree is not None else PointIndex(points)
    patches = gather_patches(search, points, np.asarray(seeds, dtype=np.int64), radius, num_points, sampling=sampling).take()
    viewpoint = None if frame == "shot" or sensor is None else np.asarray(sensor, dtype=np.float64)
    feats, frames = canonical_node_features(points, normals, patches, frame, viewpoint)
    mask, index = patches.mask, patches.index
    if width is not None:
        feats, mask, index = (_fit(a, width) for a in (feats, mask, index))
    return PatchArrays(feats=feats, mask=mask, index=index, frames=frames)


def _fit(a: np.ndarray, width: int) -> np.ndarray:
    """(S, P, ...) zero-padded or trimmed to (S, width, ...)."""
    if a.shape[1] >= width:
        return a[:, :width]
    out = np.zeros((a.shape[0], width) + a.shape[2:], dtype=a.dtype)
    out[:, : a.shape[1]] = a
    return out


@dataclass
class PairSet:
    """S matched patch pairs: an anchor patch and its positive, the same surface point in two clouds.

    Attributes:
        anchor_feats, pos_feats: (S, P, 6) float32 canonical node features.
        anchor_mask, pos_mask: (S, P) bool validity.
        group: (S,) int64 the frame ``world`` is in (a scan, or a set of scans registered together).
        world: (S, 3) float64 the anchor seed's position in its group's frame (to keep patches
            that overlap an anchor's from serving as its negatives).
        radius: (S,) float64 patch radius, in the units of ``world``.
    """

    anchor_feats: np.ndarray
    anchor_mask: np.ndarray
    pos_feats: np.ndarray
    pos_mask: np.ndarray
    group: np.ndarray
    world: np.ndarray
    radius: np.ndarray

    def __len__(self) -> int:
        return len(self.group)

    @classmethod
    def empty(cls, width: int) -> PairSet:
        """No pairs, patches ``width`` slots wide."""
        z = np.zeros((0, width), dtype=bool)
        f = np.zeros((0, width, 6), dtype=np.float32)
        return cls(f, z, f.copy(), z.copy(), np.zeros(0, dtype=np.int64), np.zeros((0, 3)), np.zeros(0))

    @classmethod
    def concat(cls, sets: list[PairSet], width: int) -> PairSet:
        """The pairs of ``sets`` one after the other (an empty set of ``width`` slots when there are none)."""
        sets = [s for s in sets if len(s)]
        if not sets:
            return cls.empty(width)
        return cls(**{f.name: np.concatenate([getattr(s, f.name) for s in sets]) for f in fields(cls)})

    def take(self, rows: np.ndarray) -> PairSet:
        """The pairs ``rows`` (S',) in that order."""
        return PairSet(**{f.name: getattr(self, f.name)[rows] for f in fields(self)})


@dataclass(frozen=True)
class Cloud:
    """A prepared cloud in its own coordinates: points (N, 3) float64, unit normals (N, 3), sensor (3,) or None."""

    points: np.ndarray
    normals: np.ndarray
    sensor: np.ndarray | None


def patch_pairs(anchor: Cloud, anchor_seeds: np.ndarray, positive: Cloud, positive_seeds: np.ndarray, *, radius: float,
                patch_size: int, graph: GraphConfig, group: int, world: np.ndarray) -> PairSet:
    """Pairs of patches around ``anchor_seeds`` (S,) of ``anchor`` and ``positive_seeds`` (S,) of ``positive``.

    Args:
        anchor, positive: the two clouds, each described in its own coordinates with its own sensor.
        radius: patch radius of every pair; patch_size: members per patch (the model's).
        graph: the network's patch rules (frame, sampling).
        group, world: the pairs' group and the anchors' (S, 3) positions in that group's frame.
    """
    rules = dict(frame=graph.frame, sampling=graph.sampling, width=patch_size)
    a = _cut_centred(anchor, anchor_seeds, radius, patch_size, rules)
    p = _cut_centred(positive, positive_seeds, radius, patch_size, rules)
    count = len(anchor_seeds)
    return PairSet(a.feats, a.mask, p.feats, p.mask, np.full(count, group, dtype=np.int64),
                   np.asarray(world, dtype=np.float64).reshape(count, 3), np.full(count, float(radius)))


def _cut_centred(cloud: Cloud, seeds: np.ndarray, radius: float, patch_size: int, rules: dict) -> PatchArrays:
    """:func:`cut_patches` on ``cloud`` moved to its centroid, as the extractor describes (float32 features stay exact)."""
    centre = cloud.points.mean(axis=0)
    sensor = None if cloud.sensor is None else cloud.sensor - centre
    return cut_patches(cloud.points - centre, cloud.normals, seeds, radius, patch_size, sensor=sensor, **rules)
