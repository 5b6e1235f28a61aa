"""Stage 1: rendered primitive corners cut into labelled patch pairs (cached to disk), and their loss."""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from graphite_features.network import GraphConfig, GraphiteNet

from .batches import to_device, trim
from .cache import save_npz_atomic
from .corners import CornerViews, generate_corner_views
from .losses import descriptor_triplet, masked_mse, score_loss
from .patch_data import cut_patches, hop_targets

#: Stage-1 scale: voxel 0.05; the patch radius is drawn per corner in this range of voxels
#: (3DMatch's 15 cm at 2.5 cm is 6), so the network meets both sparse and dense patches.
VOXEL_SIZE = 0.05
RADIUS_VOXELS = (5.0, 10.0)
#: Seeds are drawn within this fraction of the radius from the corner, independently per view.
SEED_JITTER = 0.25
#: Corners rendered per call of generate_corner_views (each chunk has its own seed).
_CHUNK = 64
#: Version of the cached data layout and generator; part of the cache key.
_CACHE_VERSION = 3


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


@dataclass
class CornerBatch:
    """Corner pairs ``idx`` on the device, both views stacked: patch 2i is view 1, 2i+1 view 2 of pair i.

    Attributes:
        feats: (2B, W, 6) float32; mask: (2B, W) bool; values: (2B, W) float32 node targets;
        scores: (2B,) float32 score targets. W is the widest valid patch of the batch.
    """

    feats: torch.Tensor
    mask: torch.Tensor
    values: torch.Tensor
    scores: torch.Tensor


def corner_batch(data: CornerPatchSet, idx: np.ndarray, device: torch.device | str) -> CornerBatch:
    """Gather corner pairs ``idx`` (B,) of ``data`` into a :class:`CornerBatch`."""
    b = len(idx)
    feats = data.feats[idx].reshape(2 * b, *data.feats.shape[2:])
    mask, feats, values = trim(data.mask[idx].reshape(2 * b, -1), feats, data.values[idx].reshape(2 * b, -1))
    feats_t, mask_t, values_t, scores_t = to_device(device, feats, mask, values, np.repeat(data.scores[idx], 2))
    return CornerBatch(feats_t, mask_t, values_t, scores_t)


def corner_loss(model: GraphiteNet, data: CornerPatchSet, idx: np.ndarray, device: torch.device | str,
                margin: float) -> tuple[torch.Tensor, dict[str, float]]:
    """L_D + L_V + L_S of the Graphite paper on corner pairs ``idx``; returns (total, parts)."""
    batch = corner_batch(data, idx, device)
    out = model.forward_patches(batch.feats, batch.mask)
    b = len(idx)
    d = out.descriptors.view(b, 2, -1)
    l_d = descriptor_triplet(d[:, 0], d[:, 1], torch.eye(b, dtype=torch.bool, device=d.device), margin)
    l_v = masked_mse(out.values, batch.values, batch.mask.float())
    l_s = score_loss(out.scores, batch.scores)
    return l_d + l_v + l_s, {"L_D": l_d.item(), "L_V": l_v.item(), "L_S": l_s.item()}


class CornerStage:
    """Stage 1: descriptor, value and score losses on synthetic corner pairs.

    Args:
        steps: optimiser steps. num_corners: corner pairs generated. batch_size: pairs per step.
        margin: triplet margin. patch_size: points per patch. graph: the patch-graph rule of the labels.
    """

    name = "corners"

    def __init__(self, *, steps: int, num_corners: int, batch_size: int, margin: float = 1.0,
                 patch_size: int = 225, graph: GraphConfig | None = None) -> None:
        self.steps = steps
        self.num_corners = num_corners
        self.batch_size = batch_size
        self.margin = margin
        self.patch_size = patch_size
        self.graph = graph or GraphConfig()
        self.data: CornerPatchSet | None = None

    def prepare(self, seed: int, cache_dir: Path, progress: bool) -> None:
        """Load the corner set from ``cache_dir`` or build it (once per object)."""
        if self.data is None:
            self.data = load_or_build_stage1(self.num_corners, seed, cache_dir, self.patch_size,
                                             edge_factor=self.graph.edge_factor, frame=self.graph.frame,
                                             sampling=self.graph.sampling, progress=progress)

    def _draw(self, rng: np.random.Generator, size: int) -> np.ndarray:
        return rng.choice(len(self.data), size=min(size, len(self.data)), replace=False)

    def loss(self, model: GraphiteNet, rng: np.random.Generator, device: torch.device) -> tuple[torch.Tensor, dict[str, float]]:
        return corner_loss(model, self.data, self._draw(rng, self.batch_size), device, self.margin)

    def score_replay(self, model: GraphiteNet, rng: np.random.Generator, device: torch.device,
                     batch_size: int) -> torch.Tensor:
        """L_S alone on ``batch_size`` corner pairs drawn with ``rng`` (replayed by later stages)."""
        batch = corner_batch(self.data, self._draw(rng, batch_size), device)
        return score_loss(model.forward_patches(batch.feats, batch.mask).scores, batch.scores)


def _view_patch(points, normals, apex, rng, radius, patch_size, frame="shot", sensor=None, sampling="nearest"):
    near = np.flatnonzero(np.linalg.norm(points - apex, axis=1) <= SEED_JITTER * radius)
    if len(near) == 0:
        near = np.array([int(np.argmin(np.linalg.norm(points - apex, axis=1)))])
    seed = np.array([rng.choice(near)], dtype=np.int64)
    patch = cut_patches(points, normals, seed, radius, patch_size, frame=frame, sensor=sensor, sampling=sampling)
    members = patch.index[0][patch.mask[0]]
    key = int(np.argmin(np.linalg.norm(points[members] - apex, axis=1)))  # sampled point nearest the corner
    return patch.feats[0], patch.mask[0], key


def corner_patches(views: list[CornerViews], seed: int, patch_size: int = 225,
                   edge_factor: float = GraphConfig.edge_factor, frame: str = GraphConfig.frame,
                   sampling: str = GraphConfig.sampling) -> CornerPatchSet:
    """Cut one patch per view near each corner and label it.

    With ``frame="toldi"`` or ``"axial"`` each patch's frame faces its camera (the viewpoint a scan is described
    with); ``"shot"`` patches ignore the cameras, as the bundled weights were trained.
    """
    rng = np.random.default_rng(seed)
    c = len(views)
    feats = np.zeros((c, 2, patch_size, 6), dtype=np.float32)
    mask = np.zeros((c, 2, patch_size), dtype=bool)
    keys = np.zeros((c, 2), dtype=np.int64)
    for i, v in enumerate(views):
        radius = rng.uniform(*RADIUS_VOXELS) * VOXEL_SIZE
        for k, (pts, nrm, cam) in enumerate(((v.points1, v.normals1, v.cam1), (v.points2, v.normals2, v.cam2))):
            f, m, key = _view_patch(pts, nrm, v.apex, rng, radius, patch_size, frame, cam[:3, 3], sampling)
            feats[i, k, : f.shape[0]], mask[i, k, : m.shape[0]], keys[i, k] = f, m, key
    values = np.zeros((c, 2, patch_size), dtype=np.float32)
    flat_f, flat_m, flat_k = feats.reshape(2 * c, patch_size, 6), mask.reshape(2 * c, patch_size), keys.reshape(-1)
    for s in range(0, 2 * c, 256):
        values.reshape(2 * c, patch_size)[s:s + 256] = hop_targets(flat_f[s:s + 256], flat_m[s:s + 256], flat_k[s:s + 256], edge_factor)
    scores = np.array([v.score for v in views], dtype=np.float32)
    return CornerPatchSet(feats, mask, values, scores)


def load_or_build_stage1(num_corners: int, seed: int, cache_dir: Path, patch_size: int = 225, *,
                         edge_factor: float = GraphConfig.edge_factor, frame: str = GraphConfig.frame,
                         sampling: str = GraphConfig.sampling, progress: bool = False) -> CornerPatchSet:
    """Stage-1 set from ``cache_dir`` if built before with the same settings, else build and cache it."""
    key = json.dumps({"n": num_corners, "seed": seed, "p": patch_size, "voxel": VOXEL_SIZE, "r": RADIUS_VOXELS,
                      "jitter": SEED_JITTER, "edge": edge_factor, "frame": frame, "sampling": sampling,
                      "v": _CACHE_VERSION})
    path = Path(cache_dir) / f"stage1-{hashlib.sha1(key.encode()).hexdigest()[:12]}.npz"
    if path.is_file():
        with np.load(path) as z:
            return CornerPatchSet(z["feats"], z["mask"], z["values"], z["scores"])
    views = []
    with tqdm(total=num_corners, desc="stage 1 data", disable=not progress, leave=False) as bar:
        for start in range(0, num_corners, _CHUNK):
            n = min(_CHUNK, num_corners - start)
            views += generate_corner_views(n, seed=seed * 100003 + start, voxel_size=VOXEL_SIZE)
            bar.update(n)
    data = corner_patches(views, seed, patch_size, edge_factor, frame, sampling)
    save_npz_atomic(path, feats=data.feats, mask=data.mask, values=data.values, scores=data.scores)
    return data
