"""Descriptor matching: nearest neighbours in descriptor space, optionally mutual."""

from __future__ import annotations

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from .errors import InvalidArgumentError


def _as_descriptor_array(features, name: str) -> np.ndarray:
    """(N, D) float array from an array, an Open3D Feature ((D, N)) or GraphiteFeatures."""
    if isinstance(features, o3d.pipelines.registration.Feature):
        arr = np.asarray(features.data).T
    elif hasattr(features, "descriptors"):
        arr = np.asarray(features.descriptors)
    else:
        arr = np.asarray(features)
    if arr.ndim != 2 or arr.shape[0] == 0 or arr.shape[1] == 0:
        raise InvalidArgumentError(f"{name} must be non-empty (N, D) descriptors, got shape {arr.shape}")
    if not np.issubdtype(arr.dtype, np.number) or not np.isfinite(arr).all():
        raise InvalidArgumentError(f"{name} must hold finite numbers")
    return arr


def match(features_a, features_b, *, mutual: bool = True) -> np.ndarray:
    """Match descriptors of A to B by nearest neighbour (Euclidean distance).

    Unlike Open3D's ``correspondences_from_features``, the mutual filter never falls back to
    one-way matches behind your back, and the descriptor dimensions are checked.

    Args:
        features_a: (N, D) array, Open3D ``Feature`` or ``GraphiteFeatures``.
        features_b: (M, D), same kinds.
        mutual: keep only pairs that are each other's nearest neighbour.

    Returns:
        (K, 2) int32 rows (index into A, index into B), sorted by the A index; ready for
        ``open3d.utility.Vector2iVector``.

    Raises:
        InvalidArgumentError: empty inputs, non-finite values, or different dimensions.
    """
    a = _as_descriptor_array(features_a, "features_a")
    b = _as_descriptor_array(features_b, "features_b")
    if a.shape[1] != b.shape[1]:
        raise InvalidArgumentError(f"descriptor dimensions differ: features_a has {a.shape[1]}, features_b has {b.shape[1]}")
    a = a.astype(np.float32, copy=False)
    b = b.astype(np.float32, copy=False)
    _, ab = cKDTree(b).query(a, k=1, workers=-1)
    rows = np.arange(len(a))
    if mutual:
        _, ba = cKDTree(a).query(b, k=1, workers=-1)
        keep = ba[ab] == rows
        rows, ab = rows[keep], ab[keep]
    return np.ascontiguousarray(np.stack([rows, ab], axis=1), dtype=np.int32)
