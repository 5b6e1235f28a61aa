"""Training losses of the Graphite paper: ratio triplet losses on descriptors and values, MSE on targets.

The descriptor losses are the SDK's (:mod:`graphite_features.adapt.losses`), which adaptation shares.
"""

from __future__ import annotations

import torch

from graphite_features.adapt.losses import descriptor_triplet, ratio_triplet

__all__ = ["carried_values", "descriptor_triplet", "masked_mse", "ratio_triplet", "rotate_about", "score_loss", "value_triplet"]


def masked_mse(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean squared error over valid entries. pred, target, mask: same shape."""
    return ((pred - target) ** 2 * mask).sum() / mask.sum().clamp(min=1)


def score_loss(scores: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Score loss L_S: mean squared error of predicted patch scores (B,) against targets (B,)."""
    return ((scores - target) ** 2).mean()


def carried_values(values_q: torch.Tensor, xyz_p: torch.Tensor, xyz_q: torch.Tensor, mask_q: torch.Tensor,
                   k: int = 3) -> tuple[torch.Tensor, torch.Tensor]:
    """Values of Q's patch carried to P's nodes by inverse-distance weights over k nearest Q nodes.

    Shape:
        values_q: (B, Q); xyz_p: (B, P, 3) P's nodes in Q's frame; xyz_q: (B, Q, 3); mask_q: (B, Q).
        Returns carried (B, P) and the distance to the nearest Q node (B, P).
    """
    with torch.no_grad():
        d = torch.cdist(xyz_p, xyz_q).masked_fill(~mask_q[:, None, :], float("inf"))
        kk = min(k, d.shape[2])
        dk, ik = d.topk(kk, dim=2, largest=False)
        w = 1.0 / (dk + 1e-3)
        w = torch.where(torch.isfinite(dk), w, torch.zeros_like(w))
        w = w / w.sum(dim=2, keepdim=True).clamp(min=1e-12)
    gathered = values_q.gather(1, ik.reshape(ik.shape[0], -1)).view_as(ik)
    return (gathered * w).sum(dim=2), dk[..., 0]


def rotate_about(xyz: torch.Tensor, axis: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rotate points (B, P, 3) about unit axes (B, 3) through the origin by angles (B,) (Rodrigues)."""
    c, s = angle.cos()[:, None, None], angle.sin()[:, None, None]
    a = axis[:, None, :]
    dot = (xyz * a).sum(dim=2, keepdim=True)
    return xyz * c + torch.cross(a.expand_as(xyz), xyz, dim=2) * s + a * dot * (1 - c)


def value_triplet(values_p, values_q, xyz_p, xyz_q, mask_p, mask_q, axis_q, angle, margin: float = 1.0,
                  max_gap: float = 0.15) -> torch.Tensor:
    """Stage-2 value loss: values must agree under the true alignment more than under a wrong one.

    Positive: Q's values carried to P's nodes under the true pose. Negative: the same after
    rotating P's nodes about the axis ``axis_q`` through the seed by ``angle``. Nodes with no Q
    node within ``max_gap`` (patch-radius units) are ignored. Constant value maps score 0.5, so the
    loss rewards maps that are repeatable and distinctive, with no direct value supervision.
    """
    pos, gap = carried_values(values_q, xyz_p, xyz_q, mask_q)
    neg, gap_n = carried_values(values_q, rotate_about(xyz_p, axis_q, angle), xyz_q, mask_q)
    m = (mask_p & (gap < max_gap) & (gap_n < max_gap)).float()
    count = m.sum(dim=1).clamp(min=1)
    d_pos = (((values_p - pos) ** 2) * m).sum(dim=1) / count
    d_neg = (((values_p - neg) ** 2) * m).sum(dim=1) / count
    ok = m.sum(dim=1) >= 8
    return ratio_triplet(d_pos[ok], d_neg[ok], margin) if ok.any() else values_p.sum() * 0.0
