"""Descriptor matching: nearest neighbours in descriptor space, optionally mutual."""

from __future__ import annotations

import numpy as np
import open3d as o3d

from .errors import InvalidArgumentError

#: Bytes of one block of the distance matrix (rows of A x all of B, float64).
BLOCK_BYTES = 64 * 2**20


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
    ab, ba = _nearest_checked(features_a, features_b, both=mutual)
    rows = np.arange(len(ab))
    if mutual:
        keep = ba[ab] == rows
        rows, ab = rows[keep], ab[keep]
    return np.ascontiguousarray(np.stack([rows, ab], axis=1), dtype=np.int32)


def match_plain_and_mutual(features_a, features_b) -> tuple[np.ndarray, np.ndarray]:
    """``(match(a, b, mutual=False), match(a, b, mutual=True))`` from one distance pass (arguments as :func:`match`)."""
    ab, ba = _nearest_checked(features_a, features_b, both=True)
    rows = np.arange(len(ab))
    plain = np.ascontiguousarray(np.stack([rows, ab], axis=1), dtype=np.int32)
    return plain, plain[ba[ab] == rows]


def _nearest_checked(features_a, features_b, both: bool) -> tuple[np.ndarray, np.ndarray | None]:
    """:func:`_nearest` on validated descriptors of the same dimension (the checks of :func:`match`)."""
    a = _as_descriptor_array(features_a, "features_a")
    b = _as_descriptor_array(features_b, "features_b")
    if a.shape[1] != b.shape[1]:
        raise InvalidArgumentError(f"descriptor dimensions differ: features_a has {a.shape[1]}, features_b has {b.shape[1]}")
    return _nearest(a.astype(np.float32, copy=False), b.astype(np.float32, copy=False), both=both)


def _nearest(a: np.ndarray, b: np.ndarray, both: bool) -> tuple[np.ndarray, np.ndarray | None]:
    """Exact nearest neighbours by brute force: (N,) index into B of each A row, and with ``both``
    the (M,) index into A of each B row; ties go to the lower index.

    Squared distances ||a||^2 - 2 a.b + ||b||^2 come from float64 matrix products over blocks of A
    rows (at most ``BLOCK_BYTES`` each): a float32 product of 32-D unit vectors rounds distances
    near 1e-7 and would break near-ties differently from an exact search. A KD-tree is slow in
    32 dimensions; the products run on BLAS.
    """
    a64, b64 = a.astype(np.float64), b.astype(np.float64)
    a_sq, b_sq = np.einsum("ij,ij->i", a64, a64), np.einsum("ij,ij->i", b64, b64)
    step = max(1, BLOCK_BYTES // (8 * len(b64)))
    ab = np.empty(len(a64), dtype=np.int64)
    col_best = np.full(len(b64), np.inf) if both else None
    col_arg = np.zeros(len(b64), dtype=np.int64) if both else None
    bt = np.ascontiguousarray(b64.T)
    buf = np.empty((min(step, len(a64)), len(b64)))  # one block, reused
    for s in range(0, len(a64), step):
        d = np.matmul(a64[s:s + step], bt, out=buf[:len(a64[s:s + step])])
        d *= -2.0
        d += b_sq
        d += a_sq[s:s + step, None]
        ab[s:s + len(d)] = d.argmin(1)
        if both:
            v = d.min(0)
            i = (d == v).argmax(0)  # the first row at the minimum; d.argmin(0) would copy the block
            better = v < col_best  # strict: an earlier block keeps a tie
            col_best[better], col_arg[better] = v[better], i[better] + s
    return ab, col_arg


def match_candidates(features_a, features_b, k: int = 1) -> np.ndarray:
    """Several candidate matches per descriptor: the ``k`` nearest B rows of every A row and the ``k``
    nearest A rows of every B row, each pair once, best first.

    A robust estimator that checks matches against each other (:mod:`graphite_features.consensus`)
    finds more correct matches here than among the mutual nearest neighbours alone, which keep one
    match per descriptor at most and drop a correct one whenever another descriptor is nearer.

    Args:
        features_a: (N, D) array, Open3D ``Feature`` or ``GraphiteFeatures``.
        features_b: (M, D), same kinds.
        k: candidates per descriptor in each direction (>= 1); k = 1 gives the union of the two
            one-way nearest-neighbour matchings.

    Returns:
        (K, 2) int32 rows (index into A, index into B): the mutual nearest neighbours first (as
        :func:`match` finds them), then the rest by increasing descriptor distance.

    Raises:
        InvalidArgumentError: as :func:`match`, or k < 1.
    """
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise InvalidArgumentError(f"k must be an integer >= 1, got {k!r}")
    a = _as_descriptor_array(features_a, "features_a")
    b = _as_descriptor_array(features_b, "features_b")
    if a.shape[1] != b.shape[1]:
        raise InvalidArgumentError(f"descriptor dimensions differ: features_a has {a.shape[1]}, features_b has {b.shape[1]}")
    a64, b64 = a.astype(np.float32).astype(np.float64), b.astype(np.float32).astype(np.float64)
    ab, ba = _nearest(a64, b64, both=True)
    if k == 1:
        near_b, near_a = ab[:, None], ba[:, None]
    else:
        near_b, near_a = _k_nearest(a64, b64, min(int(k), len(b64))), _k_nearest(b64, a64, min(int(k), len(a64)))
    rows = np.concatenate([np.stack([np.repeat(np.arange(len(a64)), near_b.shape[1]), near_b.ravel()], axis=1),
                           np.stack([near_a.ravel(), np.repeat(np.arange(len(b64)), near_a.shape[1])], axis=1)])
    keys = np.unique(rows[:, 0] * len(b64) + rows[:, 1])
    i, j = keys // len(b64), keys % len(b64)
    distance = np.einsum("ij,ij->i", a64[i] - b64[j], a64[i] - b64[j])
    mutual = (ab[i] == j) & (ba[j] == i)
    order = np.lexsort((distance, ~mutual))  # mutual first, then by distance; ties keep (A, B) order
    return np.ascontiguousarray(np.stack([i[order], j[order]], axis=1), dtype=np.int32)


def _k_nearest(a: np.ndarray, b: np.ndarray, k: int) -> np.ndarray:
    """(N, k) indices into B of the k nearest B rows of every A row (float64 inputs), over blocks of A rows."""
    b_sq = np.einsum("ij,ij->i", b, b)
    step = max(1, BLOCK_BYTES // (8 * len(b)))
    out = np.empty((len(a), k), dtype=np.int64)
    bt = np.ascontiguousarray(b.T)
    for s in range(0, len(a), step):
        d = a[s:s + step] @ bt
        d *= -2.0
        d += b_sq
        out[s:s + len(d)] = np.argpartition(d, k - 1, axis=1)[:, :k]
    return out
