"""Fragment pairs: overlap from the exact poses, and matched patches at random points."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from graphite_train.patch_data import PatchArrays, cut_patches

from .fragments import Fragment, relative_pose
from .fusion import FRAGMENT_VOXEL

#: A point of one fragment overlaps the other when it lies this close to it under the true pose
#: (1.5 voxels, the overlap radius of Predator's 3DMatch pair lists).
OVERLAP_RADIUS = 0.0375


def transform(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a (4, 4) rigid transform to (N, 3) points."""
    return points @ T[:3, :3].T + T[:3, 3]


def overlap_mask(ref: Fragment, src: Fragment, T: np.ndarray | None = None, radius: float = OVERLAP_RADIUS,
                 ref_tree: cKDTree | None = None) -> np.ndarray:
    """(N_src,) bool: points of ``src`` within ``radius`` of ``ref`` once mapped by T (default the true pose)."""
    T = relative_pose(ref, src) if T is None else T
    tree = ref_tree if ref_tree is not None else cKDTree(ref.points)
    dist, _ = tree.query(transform(T, src.points), distance_upper_bound=radius)
    return np.isfinite(dist)


def overlap_ratio(ref: Fragment, src: Fragment, T: np.ndarray | None = None, radius: float = OVERLAP_RADIUS) -> float:
    """Share of ``src``'s points that overlap ``ref`` (directional: src into ref, as in gt.log)."""
    return float(overlap_mask(ref, src, T, radius).mean())


def select_pairs(fragments: list[Fragment], overlap: tuple[float, float] = (0.1, 0.9),
                 radius: float = OVERLAP_RADIUS) -> list[tuple[int, int, float]]:
    """All (ref, src, overlap) with ref < src whose overlap (at ``radius``) lies in the closed range ``overlap``."""
    trees = [cKDTree(f.points) for f in fragments]
    out = []
    for i in range(len(fragments)):
        for j in range(i + 1, len(fragments)):
            r = float(overlap_mask(fragments[i], fragments[j], radius=radius, ref_tree=trees[i]).mean())
            if overlap[0] <= r <= overlap[1]:
                out.append((i, j, r))
    return out


@dataclass
class PairPatches:
    """S matched patches of one fragment pair: anchors cut from src, positives from ref.

    Attributes:
        anchor / positive: patches (canonical features, masks, LRFs).
        anchor_xyz: (S, Pa, 3) float32 anchor members mapped into ref's frame by the true pose,
            relative to the positive's seed, in patch radii.
        positive_xyz: (S, Pb, 3) float32 positive members relative to their seed, in patch radii.
        seeds_ref: (S, 3) float64 positive seeds in ref's frame (m).
        radius: patch radius (m).
    """

    anchor: PatchArrays
    positive: PatchArrays
    anchor_xyz: np.ndarray
    positive_xyz: np.ndarray
    seeds_ref: np.ndarray
    radius: float


def pair_patches(ref: Fragment, src: Fragment, rng: np.random.Generator, *, count: int, radius: float,
                 patch_size: int = 225, voxel: float = FRAGMENT_VOXEL, frame: str = "shot",
                 sampling: str = "nearest") -> PairPatches | None:
    """Patches at ``count`` random overlapping points of ``src`` and at their true images in ``ref``.

    ``frame`` is the LRF rule; with ``"toldi"`` or ``"axial"`` each patch faces its fragment's first camera (the
    origin of the fragment's frame), the viewpoint 3DMatch fragments are described with;
    ``sampling`` is the patch-member rule.

    A random point of src is kept when ref has a point within one voxel of its image under the
    true pose; that nearest ref point is the positive's seed. Returns None when fewer than 4
    seeds survive.
    """
    T = relative_pose(ref, src)
    tree = cKDTree(ref.points)
    warped = transform(T, src.points)
    dist, nearest = tree.query(warped, distance_upper_bound=voxel)
    candidates = np.flatnonzero(np.isfinite(dist))
    if len(candidates) < 4:
        return None
    seeds_src = np.sort(rng.choice(candidates, size=min(count, len(candidates)), replace=False))
    seeds_ref = nearest[seeds_src]
    rules = dict(frame=frame, sensor=np.zeros(3), sampling=sampling)
    anchor = cut_patches(src.points, src.normals, seeds_src, radius, patch_size, **rules)
    positive = cut_patches(ref.points, ref.normals, seeds_ref, radius, patch_size, tree=tree, **rules)
    centre = ref.points[seeds_ref][:, None, :]
    anchor_xyz = (warped[anchor.index] - centre) / radius
    positive_xyz = (ref.points[positive.index] - centre) / radius
    return PairPatches(anchor=anchor, positive=positive, anchor_xyz=anchor_xyz.astype(np.float32),
                       positive_xyz=positive_xyz.astype(np.float32), seeds_ref=ref.points[seeds_ref], radius=radius)
