"""The "scan-score" detector stage: the score head learns which scan patches match, descriptors fixed.

The keypoint branch (layers 4-6) and the score head train on matched patches of the scan-like
pairs; the trunk and the descriptor head are frozen (:func:`freeze_descriptor`), so a network
fine-tuned here gives exactly the descriptors it started with and only its scores (and keypoint
values) change.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from graphite_features.network import GraphiteNet
from graphite_train.batches import to_device
from graphite_train.losses import score_loss
from graphite_train.trainer import Trainer

from .dataset import ScanDataConfig, ScanPatchSet, load_or_build_scan_set
from .stage import check_patch_rules, draw_pairs, not_negative_mask, stack_pairs, value_term


class DetectorTrainer(Trainer):
    """A Trainer whose network starts from ``init``'s weights with the descriptor path frozen."""

    def __init__(self, *args, init: GraphiteNet, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.init = init

    def new_model(self) -> GraphiteNet:
        model = super().new_model()
        model.load_state_dict(self.init.state_dict())
        return freeze_descriptor(model)


def freeze_descriptor(model: GraphiteNet) -> GraphiteNet:
    """Stop gradients into the trunk and the descriptor head of ``model`` (in place; returned)."""
    for module in (model.trunk, model.descriptor_head):
        module.requires_grad_(False)
    return model


def matchability(anchor: torch.Tensor, positive: torch.Tensor, not_negative: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """How clearly each patch's true partner beats its nearest wrong one, in [0, 1].

    Args:
        anchor, positive: (B, D) unit descriptors of matching patches (row i matches row i).
        not_negative: (B, B) bool, True where positive j may not serve as anchor i's negative.

    Returns:
        (B,) for the anchors and (B,) for the positives: 1 - d_pos / d_neg clipped at 0, with d_neg
        the distance to the nearest allowed patch of the other side (1: far clearer than any
        negative; 0: a negative is at least as close, so nearest-neighbour matching would fail).
        Patches with no allowed negative get 1.
    """
    with torch.no_grad():
        d_pos = (anchor - positive).norm(dim=1)
        dist = torch.cdist(anchor, positive).masked_fill(not_negative, float("inf"))
        targets = []
        for d_neg in (dist.min(dim=1).values, dist.min(dim=0).values):
            targets.append((1.0 - d_pos / d_neg.clamp(min=1e-8)).clamp(min=0.0))
    return targets[0], targets[1]


@dataclass
class ScanScoreStage:
    """Detector fine-tuning over the scan-like set, for the Trainer (``prepare`` then ``loss`` per step).

    Loss: L_S, the squared error of every anchor's and positive's score against its
    :func:`matchability` among the batch (the hardest in-batch negative of the other side,
    near-positives excluded), + ``value_weight`` * the value triplet of the scan stage, which keeps
    the keypoint values repeatable while layers 4-5 change under the score.

    Attributes:
        steps: optimiser steps. mesh_dir: shared meshes for the clutter. data: generator
        configuration (must match the network's frame and sampling). batch_size: patch pairs per
        step (more pairs: harder negatives, closer to a fragment's thousands of patches).
        exclude_radius: near-positive exclusion, in patch radii. value_weight: weight of the value triplet.
    """

    steps: int
    mesh_dir: Path | None = None
    data: ScanDataConfig = field(default_factory=ScanDataConfig)
    batch_size: int = 128
    margin: float = 1.0
    exclude_radius: float = 1.5
    value_weight: float = 1.0
    name: str = "scan-score"
    dataset: ScanPatchSet | None = field(default=None, repr=False)
    metadata: dict = field(default_factory=dict)

    def prepare(self, seed: int, cache_dir: Path, progress: bool) -> None:
        """Build the set for ``seed`` (or load it from ``cache_dir``)."""
        if self.dataset is None:
            self.dataset = load_or_build_scan_set(self.data, seed, Path(cache_dir), self.mesh_dir, progress)
            self.metadata = {"score_data": {**asdict(self.data), "seed": seed, "patch_pairs": len(self.dataset)}}

    def loss(self, model: GraphiteNet, rng: np.random.Generator, device: torch.device) -> tuple[torch.Tensor, dict[str, float]]:
        """Loss of one batch drawn with ``rng``; returns (total, parts)."""
        data = self.dataset
        if data is None:
            raise RuntimeError("ScanScoreStage.loss called before prepare")
        check_patch_rules(model, self.data)
        idx, anchors, positives = draw_pairs(data, self.batch_size, rng)
        b = len(idx)
        out = model.forward_patches(*stack_pairs(anchors[1], anchors[0], positives[1], positives[0], device))
        not_neg = to_device(device, not_negative_mask(data.scene[idx], data.seeds_world[idx], data.radius[idx],
                                                      self.exclude_radius))[0]
        target_a, target_p = matchability(out.descriptors[:b], out.descriptors[b:], not_neg)
        target = torch.cat([target_a, target_p])
        l_s = score_loss(out.scores, target)
        loss, parts = l_s, {"L_S": float(l_s.item()), "match": float(target.mean().item())}
        if self.value_weight > 0:
            l_v = value_term(out.values, data, idx, anchors, positives, rng, device, self.margin)
            loss, parts["L_Vt"] = loss + self.value_weight * l_v, float(l_v.item())
        return loss, parts
