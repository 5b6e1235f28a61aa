"""The losses of adaptation (and of the trainer, which imports them): ratio triplet, hardest negative, distillation.

Dimension letters: B patch pairs, D descriptor length.
"""

from __future__ import annotations

import numpy as np
import torch

_EPS = 1e-8


def ratio_triplet(d_pos: torch.Tensor, d_neg: torch.Tensor, margin: float = 1.0) -> torch.Tensor:
    """Graphite's triplet loss |r - p| / (|r - p| + m |r - n|), averaged. d_pos, d_neg: (B,)."""
    return (d_pos / (d_pos + margin * d_neg + _EPS)).mean()


def descriptor_triplet(anchor: torch.Tensor, positive: torch.Tensor, not_negative: torch.Tensor,
                       margin: float = 1.0, use_anchor: torch.Tensor | None = None) -> torch.Tensor:
    """Descriptor loss L_D with the hardest in-batch negative.

    Args:
        anchor, positive: (B, D) unit descriptors of matching patches.
        not_negative: (B, B) bool, True where positive j must not serve as anchor i's negative
            (the diagonal, and patches that overlap i's).
        use_anchor: optional (B,) bool; pairs marked False add no term of their own but their
            positives still serve as negatives of the others.

    Returns:
        The mean ratio triplet over the anchors that have a negative (0, with a gradient, when none has).
    """
    d_pos = (anchor - positive).norm(dim=1)
    dist = torch.cdist(anchor, positive)  # (B, B)
    d_neg = dist.masked_fill(not_negative, float("inf")).min(dim=1).values
    ok = torch.isfinite(d_neg)
    if use_anchor is not None:
        ok = ok & use_anchor
    return ratio_triplet(d_pos[ok], d_neg[ok], margin) if ok.any() else anchor.sum() * 0.0


def not_negative_mask(group: np.ndarray, seeds_world: np.ndarray, radius: np.ndarray, exclude: float, *,
                      other_groups: bool = True) -> np.ndarray:
    """(B, B) bool: True where positive j may not serve as anchor i's negative.

    Args:
        group: (B,) the frame each pair's ``seeds_world`` is in (a room, a scan, a set of registered scans).
        seeds_world: (B, 3) the pairs' seed positions in their group's frame.
        radius: (B,) patch radii, in the units of ``seeds_world``.
        exclude: positives of the same group within this many of anchor i's patch radii overlap its
            patch: near-positives, never negatives.
        other_groups: whether positives of another group may be negatives. True when the groups are
            different places (the trainer's rooms); False when two groups may show the same place
            unknown to us (two unregistered scans of one building), so a "negative" could be a match.

    Returns:
        The mask; its diagonal is always True.
    """
    same = group[:, None] == group[None]
    close = np.linalg.norm(seeds_world[:, None] - seeds_world[None], axis=2) < exclude * radius[:, None]
    blocked = (same & close) if other_groups else (~same | close)
    return blocked | np.eye(len(group), dtype=bool)


def descriptor_distillation(student: torch.Tensor, teacher: torch.Tensor) -> torch.Tensor:
    """Mean squared distance between the student's and the (frozen) teacher's unit descriptors, (B, D) each.

    0 when they agree; 4 at most (opposite unit vectors).
    """
    return ((student - teacher) ** 2).sum(dim=1).mean()


def output_distillation(values: torch.Tensor, teacher_values: torch.Tensor, mask: torch.Tensor, scores: torch.Tensor,
                        teacher_scores: torch.Tensor) -> torch.Tensor:
    """Mean squared error of the keypoint values (B, P) over valid slots ``mask`` (B, P) plus that of the scores (B,)."""
    m = mask.float()
    values_term = (((values - teacher_values) ** 2) * m).sum() / m.sum().clamp(min=1)
    return values_term + ((scores - teacher_scores) ** 2).mean()
