"""match: exact nearest neighbours from blocked matrix products, equal to brute force and a KD-tree."""

import tracemalloc

import numpy as np
import pytest
from scipy.spatial import cKDTree

from graphite_features.errors import InvalidArgumentError
from graphite_features.matching import BLOCK_BYTES, match, match_candidates


def reference(a, b, mutual):
    """Brute force in float64 on the float32 descriptors; ties to the lower index (argmin)."""
    a, b = a.astype(np.float32).astype(np.float64), b.astype(np.float32).astype(np.float64)
    d = ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)
    ab, ba = d.argmin(1), d.argmin(0)
    rows = np.arange(len(a))
    keep = ba[ab] == rows if mutual else np.ones(len(a), bool)
    return np.stack([rows[keep], ab[keep]], axis=1).astype(np.int32)


def kdtree(a, b, mutual):
    _, ab = cKDTree(b).query(a, k=1)
    rows = np.arange(len(a))
    if mutual:
        _, ba = cKDTree(a).query(b, k=1)
        keep = ba[ab] == rows
        rows, ab = rows[keep], ab[keep]
    return np.stack([rows, ab], axis=1).astype(np.int32)


def unit(rng, n, d=32):
    x = rng.standard_normal((n, d)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def realish(rng, n):
    """Descriptor-like data: clusters of near-identical unit vectors plus exact duplicates."""
    centres = unit(rng, 20)
    x = centres[rng.integers(0, 20, n)] + 0.01 * rng.standard_normal((n, 32)).astype(np.float32)
    x[::7] = x[3]  # exact duplicates: ties broken by the lower index
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


@pytest.mark.parametrize("mutual", [False, True])
@pytest.mark.parametrize("kind", ["random", "realish"])
def test_equals_float64_brute_force(kind, mutual):
    rng = np.random.default_rng(1)
    make = unit if kind == "random" else realish
    a, b = make(rng, 700), make(rng, 500)
    b[10] = a[5]  # an exact match
    np.testing.assert_array_equal(match(a, b, mutual=mutual), reference(a, b, mutual))


@pytest.mark.parametrize("mutual", [False, True])
def test_equals_the_kdtree_without_ties(mutual):
    rng = np.random.default_rng(2)
    a, b = unit(rng, 1500), unit(rng, 1200)
    np.testing.assert_array_equal(match(a, b, mutual=mutual), kdtree(a, b, mutual))


def test_ties_go_to_the_lower_index_and_match_kdtree_distances():
    rng = np.random.default_rng(3)
    b = unit(rng, 50)
    b = np.concatenate([b, b[::-1]])  # every target twice: rows j and 99 - j
    a = b[[0, 7, 60]] + np.float32(1e-4)
    pairs = match(a, b, mutual=False)
    np.testing.assert_array_equal(pairs[:, 1], [0, 7, 39])
    d_kd, _ = cKDTree(b).query(a, k=1)
    np.testing.assert_allclose(np.linalg.norm(a - b[pairs[:, 1]], axis=1), d_kd, rtol=1e-6)


def test_accepts_float64_open3d_and_features_inputs():
    import open3d as o3d

    rng = np.random.default_rng(4)
    a, b = unit(rng, 200), unit(rng, 150)
    feat = o3d.pipelines.registration.Feature()
    feat.data = b.T.astype(np.float64)
    np.testing.assert_array_equal(match(a.astype(np.float64), feat), match(a, b))


def test_memory_is_bounded_by_blocks():
    rng = np.random.default_rng(5)
    a, b = unit(rng, 12000), unit(rng, 12000)  # a full float64 distance matrix would be 1.1 GB
    tracemalloc.start()
    try:
        pairs = match(a, b, mutual=True)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 1.5 * BLOCK_BYTES + 8 * (a.nbytes + b.nbytes), peak
    assert 0 < len(pairs) < len(a)


@pytest.mark.parametrize("a, b, message", [
    (np.zeros((0, 32)), np.zeros((5, 32)), "non-empty"),
    (np.zeros((5, 32)), np.zeros((5, 31)), "dimensions differ"),
    (np.full((5, 32), np.nan), np.zeros((5, 32)), "finite"),
])
def test_bad_input_is_one_clear_error(a, b, message):
    with pytest.raises(InvalidArgumentError, match=message):
        match(a, b)


@pytest.mark.parametrize("k", [1, 3])
def test_match_candidates_are_the_k_nearest_both_ways_mutual_first(k, monkeypatch):
    rng = np.random.default_rng(4)
    a, b = realish(rng, 120), realish(rng, 90)
    monkeypatch.setattr("graphite_features.matching.BLOCK_BYTES", 8 * 90 * 7)  # blocks of 7 rows
    got = match_candidates(a, b, k)
    d = ((a.astype(np.float64)[:, None] - b.astype(np.float64)[None]) ** 2).sum(-1)
    kth_b, kth_a = np.sort(d, axis=1)[:, k - 1], np.sort(d, axis=0)[k - 1]
    rows, cols = got[:, 0], got[:, 1]
    assert got.dtype == np.int32 and len(set(map(tuple, got.tolist()))) == len(got)
    # every row is within the k nearest of its A row or of its B row, and every A row and B row has its k
    assert ((d[rows, cols] <= kth_b[rows]) | (d[rows, cols] <= kth_a[cols])).all()
    assert np.bincount(rows, minlength=120).min() >= k and np.bincount(cols, minlength=90).min() >= k
    mutual = match(a, b, mutual=True)
    head = got[:len(mutual)]
    np.testing.assert_array_equal(head[np.argsort(head[:, 0])], mutual)
    rest = d[got[len(mutual):, 0], got[len(mutual):, 1]]
    assert (np.diff(rest) >= 0).all()


@pytest.mark.parametrize("bad", [0, -1, 1.5, True])
def test_match_candidates_refuses_a_bad_k(bad):
    with pytest.raises(InvalidArgumentError, match="k must be an integer >= 1"):
        match_candidates(np.ones((3, 4)), np.ones((3, 4)), bad)
