"""Small helpers that turn padded numpy patch arrays into device tensors."""

from __future__ import annotations

import numpy as np
import torch


def to_device(device: torch.device | str, *arrays: np.ndarray) -> list[torch.Tensor]:
    """Each array as a tensor on ``device`` (same dtype)."""
    return [torch.from_numpy(np.ascontiguousarray(a)).to(device) for a in arrays]


def trim(mask: np.ndarray, *arrays: np.ndarray) -> list[np.ndarray]:
    """Cut padded arrays (B, P, ...) to the widest valid patch in ``mask`` (B, P); returns [mask, *arrays]."""
    width = max(int(mask.sum(axis=1).max()), 1)
    return [a[:, :width] for a in (mask, *arrays)]


def pad(arr: np.ndarray, width: int) -> np.ndarray:
    """Zero-pad (B, P, ...) to (B, width, ...)."""
    out = np.zeros((arr.shape[0], width) + arr.shape[2:], dtype=arr.dtype)
    out[:, : arr.shape[1]] = arr
    return out
