"""How flat a patch is: the thickness of its members along their least-spread direction."""

from __future__ import annotations

import numpy as np


def patch_thickness(feats: np.ndarray, mask: np.ndarray, chunk: int = 4096) -> np.ndarray:
    """Square root of the smallest eigenvalue of each patch's member-position covariance.

    Args:
        feats: (S, P, >=3) canonical node features; the first three are member positions in the
            patch frame, in patch radii (any float dtype; float16 caches are read in chunks).
        mask: (S, P) bool, valid members.
        chunk: patches per block, to bound the float32 copies.

    Returns:
        (S,) float32 thickness in patch radii: 0 for a perfect plane (or a patch with under three
        members), about the noise level for a wall or floor, a sizeable fraction of 1 for a corner.
    """
    out = np.zeros(len(feats), dtype=np.float32)
    for start in range(0, len(feats), chunk):
        xyz = feats[start:start + chunk, :, :3].astype(np.float32)
        m = mask[start:start + chunk].astype(np.float32)[..., None]
        count = m.sum(axis=1)  # (C, 1)
        mean = (xyz * m).sum(axis=1) / np.maximum(count, 1.0)
        centred = (xyz - mean[:, None]) * m
        cov = np.einsum("cpi,cpj->cij", centred, centred) / np.maximum(count, 1.0)[:, :, None]
        smallest = np.linalg.eigvalsh(cov)[:, 0]
        out[start:start + chunk] = np.where(count[:, 0] >= 3, np.sqrt(np.clip(smallest, 0.0, None)), 0.0)
    return out
