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


def torch_block_reference(xyz: torch.Tensor, mask: torch.Tensor, edge_factor: float) -> torch.Tensor:
    """The builder's rule with plain torch passes over one (B, P, P) block, distances clamped
    before anything else: what the CPU fast path (numpy passes, clamping on edges only) must equal."""
    b, p, _ = xyz.shape
    far = (torch.arange(p, dtype=xyz.dtype) * 10.0 + 10.0)[None, :, None]
    pos = torch.where(mask[..., None], xyz, far)
    sq = (pos * pos).sum(dim=2)
    dist2 = torch.baddbmm(sq[:, :, None] + sq[:, None, :], pos, pos.transpose(1, 2), alpha=-2.0).clamp_(min=0.0)
    dist2.diagonal(dim1=1, dim2=2).fill_(float("inf"))
    counts = mask.sum(dim=1)
    ranked = torch.sort(dist2.amin(dim=2).masked_fill(~mask, float("inf")), dim=1).values
    spacing = ranked.gather(1, ((counts - 1).clamp(min=0) // 2)[:, None])[:, 0].sqrt()
    r = torch.where(counts > 1, edge_factor * spacing, torch.zeros_like(spacing)).nan_to_num(0.0, posinf=0.0)
    bb, jj, kk = (dist2 < (r * r)[:, None, None]).nonzero(as_tuple=True)
    d = dist2[bb, jj, kk].sqrt()
    weight = r[bb] / (r[bb] + d)
    compact = torch.cumsum(mask.reshape(-1), 0) - 1
    row, col = compact[bb * p + jj], compact[bb * p + kk]
    n = int(mask.sum())
    deg = torch.zeros(n).index_add_(0, row, weight)
    inv = deg.pow(-0.5).masked_fill_(deg == 0, 0.0)
    return torch.sparse_coo_tensor(torch.stack([row, col]), inv[row] * weight * inv[col], (n, n),
                                   check_invariants=False).coalesce()


def assert_same_graph(xyz: torch.Tensor, mask: torch.Tensor) -> None:
    adj = build_patch_graph(xyz, mask, edge_factor=2.0).adjacency.to_sparse_coo().coalesce()
    ref = torch_block_reference(xyz, mask, 2.0)
    assert torch.equal(adj.indices(), ref.indices())
    assert torch.equal(adj.values(), ref.values())  # bit for bit, not just close


def test_fast_path_equals_the_plain_block_rule_bit_for_bit():
    rng = np.random.default_rng(2)
    counts = rng.integers(1, 60, size=70)
    counts[3] = 58
    p = int(counts.max())
    xyz = np.zeros((len(counts), p, 3), dtype=np.float32)
    mask = np.zeros((len(counts), p), dtype=bool)
    for b, c in enumerate(counts):
        xyz[b, :c] = rng.uniform(-1, 1, (c, 3))
        mask[b, :c] = True
    xyz[3, 1:58:2] = xyz[3, 0:57:2]  # every point twice: spacing 0, so no edges, though rounding
    # leaves some squared distances between twins below 0
    xyz[5, 1:4] = xyz[5, 0]  # a few duplicates: rounding can make squared distances negative
    assert_same_graph(torch.from_numpy(xyz), torch.from_numpy(mask))


def test_fast_path_equals_the_plain_block_rule_on_real_patches():
    from conftest import data_path
    from scipy.spatial import cKDTree

    from graphite_features.io.conversion import estimate_normals
    from graphite_features.patches import canonical_node_features, gather_patches, select_seeds

    pts = np.load(data_path("scans", "3dmatch_pair", "src.npy")).astype(np.float64)
    pts = pts - pts.mean(axis=0)
    seeds = select_seeds(pts, 96, default_count=96, method="random")
    patches = gather_patches(cKDTree(pts), pts, seeds, 0.25, 225)
    feats, _ = canonical_node_features(pts, estimate_normals(pts, max_nn=30), patches)
    assert_same_graph(torch.from_numpy(feats[..., :3].copy()), torch.from_numpy(patches.mask))
