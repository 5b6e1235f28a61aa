"""The "scan" training stage: matched patches of scan-like fragment pairs, ratio triplet losses."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from graphite_features.adapt.losses import not_negative_mask
from graphite_features.errors import InvalidArgumentError
from graphite_features.network import GraphiteNet
from graphite_train.batches import pad, to_device, trim
from graphite_train.flatness import patch_thickness
from graphite_train.losses import descriptor_triplet, value_triplet
from graphite_train.stage1 import CornerStage

from .dataset import ScanDataConfig, ScanPatchSet


class PatchPairData(Protocol):
    """A generator configuration the stage trains on (a frozen dataclass: :class:`ScanDataConfig`, or
    :class:`graphite_train.outdoor.OutdoorDataConfig`): its patch rules and its cached set."""

    frame: str
    sampling: str

    def load_or_build(self, seed: int, cache_dir: Path, mesh_dir: Path | None = None, progress: bool = False) -> ScanPatchSet:
        """The matched patch pairs for ``seed``, from ``cache_dir`` or built and cached there."""
        ...


def turn_about_z(feats: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Canonical node features with every patch's frame turned about its z axis.

    Args:
        feats: (B, P, 6) features (x, y, z, a, b, c): positions and normals in the patch frame.
        angles: (B,) radians, one per patch.

    Returns:
        (B, P, 6) float32: (x, y) and (a, b) rotated by each patch's angle; z, c and zero
        (masked) slots unchanged. This is the feature change an x axis wrong by that angle causes.
    """
    c, s = np.cos(angles)[:, None], np.sin(angles)[:, None]
    out = np.array(feats, dtype=np.float32, copy=True)
    for i, j in ((0, 1), (3, 4)):
        u, v = feats[..., i], feats[..., j]
        out[..., i], out[..., j] = c * u - s * v, s * u + c * v
    return out


def check_patch_rules(model: GraphiteNet, data: PatchPairData) -> None:
    """RuntimeError unless the network's frame and patch-member rules are those the scan data was cut with."""
    g = model.graph_config
    if (g.frame, g.sampling) != (data.frame, data.sampling):
        raise RuntimeError(f"the network uses the {g.frame!r} frame and {g.sampling!r} patches, the scan data "
                           f"the {data.frame!r} frame and {data.sampling!r} patches")


def draw_pairs(data: ScanPatchSet, batch_size: int, rng: np.random.Generator):
    """``batch_size`` patch pairs drawn with ``rng`` (one ``rng.choice``), trimmed to their widest patch.

    Returns:
        idx (B,) sorted rows of ``data``; (mask, feats, xyz) of the anchors and of the positives.
    """
    b = min(batch_size, len(data))
    idx = np.sort(rng.choice(len(data), size=b, replace=False))
    anchors = trim(data.anchor_mask[idx], data.anchor_feats[idx], data.anchor_xyz[idx])
    positives = trim(data.pos_mask[idx], data.pos_feats[idx], data.pos_xyz[idx])
    return idx, anchors, positives


def stack_pairs(anchor_feats: np.ndarray, anchor_mask: np.ndarray, pos_feats: np.ndarray, pos_mask: np.ndarray,
                device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """Anchors then positives as one padded batch on ``device``: feats (2B, P, 6) float32, mask (2B, P)."""
    width = max(anchor_mask.shape[1], pos_mask.shape[1])
    feats = np.concatenate([pad(anchor_feats, width), pad(pos_feats, width)]).astype(np.float32)
    mask = np.concatenate([pad(anchor_mask, width), pad(pos_mask, width)])
    feats_t, mask_t = to_device(device, feats, mask)
    return feats_t, mask_t


def value_term(values: torch.Tensor, data: ScanPatchSet, idx: np.ndarray, anchors, positives, rng: np.random.Generator,
               device: torch.device, margin: float) -> torch.Tensor:
    """The value triplet of a pair batch (wrong rotations drawn with one ``rng.uniform``).

    ``values`` (2B, P): the network's keypoint values of the anchors then the positives;
    ``anchors``, ``positives``: the (mask, feats, xyz) of :func:`draw_pairs`.
    """
    (am, _, ax), (pm, _, px) = anchors, positives
    b = len(idx)
    angle = rng.uniform(np.pi / 3, 5 * np.pi / 3, b).astype(np.float32)
    tensors = to_device(device, ax.astype(np.float32), px.astype(np.float32), am, pm, data.pos_axis[idx], angle)
    return value_triplet(values[:b, : am.shape[1]], values[b:, : pm.shape[1]], *tensors, margin)


@dataclass
class ScanStage:
    """Stage over the scan-like set, for the Trainer (``prepare`` then ``loss`` per step).

    Loss: L_D (ratio triplet, hardest in-batch negative among non-near-positives) + value_weight *
    the stage-2 value triplet (values carried across the true pose against a wrong rotation), so
    the keypoint branch keeps learning repeatable maxima without direct supervision. Scans have no
    score target; with ``replay`` (the run's corner stage) its score loss on ``batch_size // 2``
    corner pairs is added with weight ``replay_weight``, as the pose-pair stage does.

    Attributes:
        steps: optimiser steps. mesh_dir: shared meshes for the clutter (training share only).
        data: generator configuration (the indoor scans', or any :class:`PatchPairData`). batch_size:
            patch pairs per step. margin: triplet m.
        exclude_radius: near-positive exclusion, in patch radii (0 keeps only the diagonal out).
        value_weight: weight of the value triplet (0 trains descriptors only).
        replay / replay_weight: corner stage whose score loss is replayed, and its weight.
        frame_jitter_deg: standard deviation (degrees) of a random turn about z given to every
            anchor and positive patch frame at each step, independently (0: none): teaches the
            descriptors to tolerate the x-axis errors the frame rule makes on real scans.
        flat_thickness: pairs whose anchor or positive patch is thinner than this
            (:func:`~graphite_train.flatness.patch_thickness`, patch radii) add no L_D term as
            anchors but still serve as negatives (0: every pair is an anchor). An experiment on
            the idea that a flat patch's hardest negatives are other flat patches, so its term
            teaches sensor noise; on redkitchen it lowered feature-match recall (model card).
    """

    steps: int
    mesh_dir: Path | None = None
    data: PatchPairData = field(default_factory=ScanDataConfig)
    batch_size: int = 64
    margin: float = 1.0
    exclude_radius: float = 1.5
    value_weight: float = 1.0
    replay: CornerStage | None = field(default=None, repr=False)
    replay_weight: float = 0.0
    frame_jitter_deg: float = 0.0
    flat_thickness: float = 0.0
    name: str = "scan"
    dataset: ScanPatchSet | None = field(default=None, repr=False)
    metadata: dict = field(default_factory=dict)
    _flat: np.ndarray | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        if not self.frame_jitter_deg >= 0:
            raise InvalidArgumentError(f"frame_jitter_deg must be >= 0 degrees, got {self.frame_jitter_deg}")
        if not 0 <= self.flat_thickness < 1:
            raise InvalidArgumentError(f"flat_thickness must be in [0, 1) patch radii, got {self.flat_thickness}")

    def flat_pairs(self) -> np.ndarray:
        """(S,) bool: pairs whose anchor or positive is thinner than ``flat_thickness`` (computed once)."""
        if self.dataset is None:
            raise RuntimeError("ScanStage.flat_pairs called before prepare")
        if self._flat is None:
            d = self.dataset
            self._flat = ((patch_thickness(d.anchor_feats, d.anchor_mask) < self.flat_thickness)
                          | (patch_thickness(d.pos_feats, d.pos_mask) < self.flat_thickness))
        return self._flat

    def prepare(self, seed: int, cache_dir: Path, progress: bool) -> None:
        """Build the set for ``seed`` (or load it from ``cache_dir``), and the replayed corners."""
        if self.replay is not None and self.replay_weight > 0:
            self.replay.prepare(seed, cache_dir, progress)
        if self.dataset is None:
            self.dataset = self.data.load_or_build(seed, Path(cache_dir), self.mesh_dir, progress)
            self.metadata = {"scan_data": {**asdict(self.data), "seed": seed, "patch_pairs": len(self.dataset)}}
        if self.flat_thickness > 0:
            self.metadata["flat_thickness"] = self.flat_thickness
            self.metadata["flat_pair_fraction"] = float(self.flat_pairs().mean())

    def loss(self, model: GraphiteNet, rng: np.random.Generator, device: torch.device) -> tuple[torch.Tensor, dict[str, float]]:
        """Loss of one batch drawn with ``rng``; returns (total, parts)."""
        _, _, loss, parts = self.batch_loss(model, rng, device)
        return loss, parts

    def batch_loss(self, model: GraphiteNet, rng: np.random.Generator, device: torch.device):
        """One batch drawn with ``rng``: (idx (B,) rows of the set, the network's output on the B anchors
        then the B positives, total loss, parts)."""
        data = self.dataset
        if data is None:
            raise RuntimeError("ScanStage.loss called before prepare")
        check_patch_rules(model, self.data)
        idx, anchors, positives = draw_pairs(data, self.batch_size, rng)
        b, af, pf = len(idx), anchors[1], positives[1]
        if self.frame_jitter_deg > 0:
            af, pf = (turn_about_z(f, rng.normal(0.0, np.radians(self.frame_jitter_deg), b)) for f in (af, pf))
        out = model.forward_patches(*stack_pairs(af, anchors[0], pf, positives[0], device), keypoints=self.value_weight > 0)
        not_neg = not_negative_mask(data.scene[idx], data.seeds_world[idx], data.radius[idx], self.exclude_radius)
        use = ~self.flat_pairs()[idx] if self.flat_thickness > 0 else None
        l_d = descriptor_triplet(out.descriptors[:b], out.descriptors[b:], *to_device(device, not_neg), self.margin,
                                 use_anchor=None if use is None else to_device(device, use)[0])
        loss, parts = l_d, {"L_D": float(l_d.item())}
        if self.value_weight > 0:
            l_v = value_term(out.values, data, idx, anchors, positives, rng, device, self.margin)
            loss, parts["L_Vt"] = loss + self.value_weight * l_v, float(l_v.item())
        if self.replay is not None and self.replay_weight > 0:
            l_s = self.replay.score_replay(model, rng, device, self.batch_size // 2)
            loss, parts["L_S"] = loss + self.replay_weight * l_s, float(l_s.item())
        return idx, out, loss, parts
