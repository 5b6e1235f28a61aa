"""Patch graphs: radius edges, weights r/(r+d), symmetric normalisation, block-diagonal batches."""

import numpy as np
import torch

from graphite_features.graph import build_patch_graph, normalized_adjacency


def dense_reference(xyz: np.ndarray, edge_factor: float) -> np.ndarray:
    """Â of one patch computed densely, straight from METHOD.md."""
    d = np.linalg.norm(xyz[:, None] - xyz[None], axis=2)
    np.fill_diagonal(d, np.inf)
    spacing = np.sort(d.min(axis=1))[(len(xyz) - 1) // 2]
    r = edge_factor * spacing
    a = np.where(d < r, r / (r + d), 0.0)
    deg = a.sum(axis=0)
    inv = np.zeros_like(deg)
    inv[deg > 0] = deg[deg > 0] ** -0.5
    return inv[:, None] * a * inv[None, :]


def test_block_diagonal_batch_equals_per_patch_dense():
    rng = np.random.default_rng(0)
    counts = [30, 17, 1, 25]
    p = max(counts)
    xyz = np.zeros((len(counts), p, 3), dtype=np.float32)
    mask = np.zeros((len(counts), p), dtype=bool)
    for b, c in enumerate(counts):
        xyz[b, :c] = rng.uniform(-1, 1, (c, 3))
        mask[b, :c] = True
    g = build_patch_graph(torch.from_numpy(xyz), torch.from_numpy(mask), edge_factor=2.0)
    dense = g.adjacency.to_dense().numpy()
    assert dense.shape == (sum(counts), sum(counts))
    offsets = np.cumsum([0] + counts)
    for b, c in enumerate(counts):
        block = dense[offsets[b]:offsets[b + 1], offsets[b]:offsets[b + 1]]
        ref = dense_reference(xyz[b, :c].astype(np.float64), 2.0) if c > 1 else np.zeros((1, 1))
        np.testing.assert_allclose(block, ref, atol=1e-5)
    off_block = dense.copy()
    for b in range(len(counts)):
        off_block[offsets[b]:offsets[b + 1], offsets[b]:offsets[b + 1]] = 0
    assert not off_block.any(), "edges must never join different patches"
    np.testing.assert_array_equal(g.batch.numpy(), np.repeat(np.arange(len(counts)), counts))
    np.testing.assert_allclose(dense, dense.T, atol=1e-7)


def test_batches_larger_than_one_chunk_match_per_patch_graphs():
    """The builder works on chunks of patches; edges and node ids must run on across chunks."""
    rng = np.random.default_rng(1)
    counts = rng.integers(1, 40, size=75)  # > 2 chunks of 32
    p = int(counts.max())
    xyz = np.zeros((len(counts), p, 3), dtype=np.float32)
    mask = np.zeros((len(counts), p), dtype=bool)
    for b, c in enumerate(counts):
        xyz[b, :c] = rng.uniform(-1, 1, (c, 3))
        mask[b, :c] = True
    dense = build_patch_graph(torch.from_numpy(xyz), torch.from_numpy(mask), edge_factor=2.0).adjacency.to_dense().numpy()
    offsets = np.cumsum([0, *counts])
    for b in range(len(counts)):
        one = build_patch_graph(torch.from_numpy(xyz[b:b + 1]), torch.from_numpy(mask[b:b + 1]), edge_factor=2.0)
        np.testing.assert_array_equal(dense[offsets[b]:offsets[b + 1], offsets[b]:offsets[b + 1]], one.adjacency.to_dense().numpy())
    assert np.count_nonzero(dense) == sum(
        np.count_nonzero(dense[offsets[b]:offsets[b + 1], offsets[b]:offsets[b + 1]]) for b in range(len(counts)))


def test_masked_slots_never_join_the_graph():
    xyz = torch.zeros(1, 6, 3)
    xyz[0, :3] = torch.tensor([[0.0, 0, 0], [0.1, 0, 0], [0.2, 0, 0]])
    mask = torch.tensor([[True, True, True, False, False, False]])  # masked slots sit at the origin
    g = build_patch_graph(xyz, mask, edge_factor=2.0)
    assert g.adjacency.shape == (3, 3)
    np.testing.assert_array_equal(g.node_slot.numpy(), [0, 1, 2])


def test_normalized_adjacency_uses_in_degree():
    ei = torch.tensor([[0, 1, 2], [2, 2, 0]])  # 0->2, 1->2, 2->0
    w = torch.tensor([1.0, 3.0, 2.0], dtype=torch.float64)
    a = normalized_adjacency(ei, w, 3).to_dense()
    # in-degrees: d_0 = 2, d_1 = 0, d_2 = 1 + 3 = 4
    assert a[2, 1] == 0  # node 1 has in-degree 0, so it sends nothing
    torch.testing.assert_close(a[2, 0], 1.0 / (2.0 ** 0.5 * 4.0 ** 0.5) * torch.ones((), dtype=torch.float64))
    torch.testing.assert_close(a[0, 2], 2.0 / (4.0 ** 0.5 * 2.0 ** 0.5) * torch.ones((), dtype=torch.float64))
