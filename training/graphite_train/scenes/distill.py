"""The "distill" stage: a student on the scan pairs reproduces a teacher's descriptors of the same patches.

The student's patches and the teacher's come from two cached scan sets that differ only in the
members per patch (``ScanDataConfig.patch_size``): the generator draws rooms, pairs, seeds and radii
from the same per-room generators whatever the member count, so row i of both sets is the same pair
of seeds. The teacher describes its own patches once, in ``prepare``; each step the student's
descriptors are pulled towards them on top of the scan stage's losses.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from graphite_features.errors import InvalidArgumentError
from graphite_features.model import GraphiteNet
from graphite_features.weights import load_weights, state_dict_checksum
from graphite_train.batches import to_device, trim

from .dataset import ScanPatchSet, load_or_build_scan_set
from .stage import ScanStage, check_patch_rules

#: Fields that must agree row by row between the student's and the teacher's scan sets.
_SAME_SEEDS = ("scene", "seeds_world", "radius")


def describe_patches(model: GraphiteNet, feats: np.ndarray, mask: np.ndarray, batch: int = 512) -> np.ndarray:
    """Descriptors of padded patches, without gradients.

    Args:
        model: the network (run in eval mode; its mode is restored).
        feats: (S, P, 6) canonical node features (any float dtype); mask: (S, P) bool validity.
        batch: patches per forward pass.

    Returns:
        (S, D) float32 unit descriptors.
    """
    device = next(model.parameters()).device
    was_training = model.training
    model.eval()
    out = []
    with torch.no_grad():
        for start in range(0, len(mask), batch):
            m, f = trim(mask[start:start + batch], feats[start:start + batch])
            f_t, m_t = to_device(device, f.astype(np.float32), m)
            out.append(model.forward_patches(f_t, m_t, keypoints=False).descriptors.cpu().numpy())
    model.train(was_training)
    return np.concatenate(out).astype(np.float32)


def check_same_seeds(student: ScanPatchSet, teacher: ScanPatchSet) -> None:
    """RuntimeError unless both sets hold the same patch pairs (rooms, seeds, radii) in the same order."""
    if len(student) != len(teacher):
        raise RuntimeError(f"the teacher's scan set has {len(teacher)} patch pairs, the student's {len(student)}: "
                           "they were not cut from the same rooms and seeds")
    for name in _SAME_SEEDS:
        if not np.array_equal(getattr(student, name), getattr(teacher, name)):
            raise RuntimeError(f"the teacher's and the student's scan sets differ in {name!r}: "
                               "they were not cut from the same rooms and seeds")


@dataclass
class DistillStage(ScanStage):
    """The scan stage plus ``distill_weight`` * L_KD, the student's squared descriptor distance to the teacher's.

    L_KD = mean over the batch's anchors and positives of ||d_student - d_teacher||^2 (both unit
    vectors, so 2 - 2 cos). The teacher describes patches of ``teacher_patch_size`` members around
    the same seeds as the student's ``data.patch_size``; it needs no labels, only the scan set.

    Attributes (besides :class:`ScanStage`'s):
        teacher: the teacher network, or a weights file / bundled model name to load it from.
        teacher_patch_size: members per patch the teacher describes (the shipped scan network: 225).
        distill_weight: weight of L_KD (> 0).
        teacher_anchor / teacher_positive: (S, D) float32 teacher descriptors, filled by ``prepare``.
    """

    teacher: GraphiteNet | str | Path | None = None
    teacher_patch_size: int = 225
    distill_weight: float = 1.0
    name: str = "distill"
    teacher_anchor: np.ndarray | None = field(default=None, repr=False)
    teacher_positive: np.ndarray | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.teacher is None:
            raise InvalidArgumentError("DistillStage needs a teacher network or weights file")
        if not self.distill_weight > 0:
            raise InvalidArgumentError(f"distill_weight must be positive, got {self.distill_weight}")
        if self.teacher_patch_size < 4:
            raise InvalidArgumentError(f"teacher_patch_size must be at least 4 members, got {self.teacher_patch_size}")

    def prepare(self, seed: int, cache_dir: Path, progress: bool) -> None:
        """The student's set (as the scan stage), then the teacher's set of the same seeds, described once."""
        super().prepare(seed, cache_dir, progress)
        if self.teacher_anchor is not None:
            return
        source = "network given in memory"
        if isinstance(self.teacher, GraphiteNet):
            teacher = self.teacher
        else:
            teacher, _ = load_weights(self.teacher)
            source = str(self.teacher)
        check_patch_rules(teacher, self.data)
        teacher_data = load_or_build_scan_set(dataclasses.replace(self.data, patch_size=self.teacher_patch_size),
                                              seed, Path(cache_dir), self.mesh_dir, progress)
        check_same_seeds(self.dataset, teacher_data)
        self.teacher_anchor = describe_patches(teacher, teacher_data.anchor_feats, teacher_data.anchor_mask)
        self.teacher_positive = describe_patches(teacher, teacher_data.pos_feats, teacher_data.pos_mask)
        self.metadata["distill"] = {"teacher": source, "teacher_sha256": state_dict_checksum(teacher.state_dict()),
                                    "teacher_patch_size": self.teacher_patch_size, "distill_weight": self.distill_weight}

    def loss(self, model: GraphiteNet, rng: np.random.Generator, device: torch.device) -> tuple[torch.Tensor, dict[str, float]]:
        """The scan stage's loss of one batch plus the weighted L_KD; returns (total, parts)."""
        if self.teacher_anchor is None:
            raise RuntimeError("DistillStage.loss called before prepare")
        idx, out, loss, parts = self.batch_loss(model, rng, device)
        b = len(idx)
        target_a, target_p = to_device(device, self.teacher_anchor[idx], self.teacher_positive[idx])
        l_kd = 0.5 * (((out.descriptors[:b] - target_a) ** 2).sum(1).mean()
                      + ((out.descriptors[b:] - target_p) ** 2).sum(1).mean())
        parts["L_KD"] = float(l_kd.item())
        return loss + self.distill_weight * l_kd, parts
