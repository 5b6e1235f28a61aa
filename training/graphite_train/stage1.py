"""Stage-1 data: rendered primitive corners cut into labelled patch pairs (cached to disk)."""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from graphite_features.config import GraphConfig

from .corners import CornerViews, generate_corner_views
from .patch_data import cut_patches, hop_targets

#: Stage-1 scale: voxel 0.05; the patch radius is drawn per corner in this range of voxels
#: (3DMatch's 15 cm at 2.5 cm is 6), so the network meets both sparse and dense patches.
VOXEL_SIZE = 0.05
RADIUS_VOXELS = (5.0, 10.0)
#: Seeds are drawn within this fraction of the radius from the corner, independently per view.
SEED_JITTER = 0.25


@dataclass
class CornerPatchSet:
    """Stage-1 training pairs (C corners, two views each, padded to width P).

    Attributes:
        feats: (C, 2, P, 6) float32 canonical features of view 1 and view 2.
        mask: (C, 2, P) bool validity.
        values: (C, 2, P) float32 node targets 1 / (1 + hops to the keypoint).
        scores: (C,) float32 saliency targets.
    """

    feats: np.ndarray
    mask: np.ndarray
    values: np.ndarray
    scores: np.ndarray

    def __len__(self) -> int:
        return len(self.scores)


def _view_patch(points, normals, apex, rng, radius, patch_size):
    near = np.flatnonzero(np.linalg.norm(points - apex, axis=1) <= SEED_JITTER * radius)
    if len(near) == 0:
        near = np.array([int(np.argmin(np.linalg.norm(points - apex, axis=1)))])
    seed = np.array([rng.choice(near)], dtype=np.int64)
    patch = cut_patches(points, normals, seed, radius, patch_size)
    members = patch.index[0][patch.mask[0]]
    key = int(np.argmin(np.linalg.norm(points[members] - apex, axis=1)))  # sampled point nearest the corner
    return patch.feats[0], patch.mask[0], key


def corner_patches(views: list[CornerViews], seed: int, patch_size: int = 225,
                   edge_factor: float = GraphConfig.edge_factor) -> CornerPatchSet:
    """Cut one patch per view near each corner and label it."""
    rng = np.random.default_rng(seed)
    c = len(views)
    feats = np.zeros((c, 2, patch_size, 6), dtype=np.float32)
    mask = np.zeros((c, 2, patch_size), dtype=bool)
    keys = np.zeros((c, 2), dtype=np.int64)
    for i, v in enumerate(views):
        radius = rng.uniform(*RADIUS_VOXELS) * VOXEL_SIZE
        for k, (pts, nrm) in enumerate(((v.points1, v.normals1), (v.points2, v.normals2))):
            f, m, key = _view_patch(pts, nrm, v.apex, rng, radius, patch_size)
            feats[i, k, : f.shape[0]], mask[i, k, : m.shape[0]], keys[i, k] = f, m, key
    values = np.zeros((c, 2, patch_size), dtype=np.float32)
    flat_f, flat_m, flat_k = feats.reshape(2 * c, patch_size, 6), mask.reshape(2 * c, patch_size), keys.reshape(-1)
    for s in range(0, 2 * c, 256):
        values.reshape(2 * c, patch_size)[s:s + 256] = hop_targets(flat_f[s:s + 256], flat_m[s:s + 256], flat_k[s:s + 256], edge_factor)
    scores = np.array([v.score for v in views], dtype=np.float32)
    return CornerPatchSet(feats, mask, values, scores)


def load_or_build_stage1(num_corners: int, seed: int, cache_dir: Path, patch_size: int = 225,
                         progress=None) -> CornerPatchSet:
    """Stage-1 set from ``cache_dir`` if built before with the same settings, else build and cache it."""
    key = json.dumps({"n": num_corners, "seed": seed, "p": patch_size, "voxel": VOXEL_SIZE, "r": RADIUS_VOXELS,
                      "jitter": SEED_JITTER, "v": 2})
    path = Path(cache_dir) / f"stage1-{hashlib.sha1(key.encode()).hexdigest()[:12]}.npz"
    if path.is_file():
        with np.load(path) as z:
            return CornerPatchSet(z["feats"], z["mask"], z["values"], z["scores"])
    views = []
    chunk = 64
    for start in range(0, num_corners, chunk):
        views += generate_corner_views(min(chunk, num_corners - start), seed=seed * 100003 + start, voxel_size=VOXEL_SIZE)
        if progress is not None:
            progress(min(start + chunk, num_corners), num_corners)
    data = corner_patches(views, seed, patch_size)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, feats=data.feats, mask=data.mask, values=data.values, scores=data.scores)
    tmp.replace(path)
    return data
