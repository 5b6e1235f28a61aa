"""Patch graphs: radius edges weighted r / (r + d), symmetric normalisation, block-diagonal batching.

A batch of B patches becomes one sparse (V, V) matrix over its V valid nodes, so each hop of
the TAG convolution is a single sparse product for the whole batch.
"""

from __future__ import annotations

import contextlib
import warnings
from dataclasses import dataclass

import numpy as np
import torch

#: Patches whose (chunk, P, P) distance block is built at once (32 x 225^2 floats = 6.5 MB).
_CHUNK = 32
#: On a GPU the block is not cache-bound and kernel launches dominate: take whole batches.
_CHUNK_GPU = 1024


@contextlib.contextmanager
def quiet_sparse_csr():
    """Hide torch's "Sparse CSR tensor support is in beta state" warning raised inside the block.

    The CSR operations used here are stable; the warning is torch's, not the caller's, so it is
    silenced locally (a caller's ``warnings.simplefilter("error")`` must not turn it into an error).
    """
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta state")
        yield


@dataclass(frozen=True)
class PatchGraph:
    """A batch of patch graphs.

    Attributes:
        adjacency: (V, V) sparse CSR float32, the normalised adjacency D^-1/2 A D^-1/2.
        batch: (V,) int64 patch id of every node.
        node_slot: (V,) int64 flat index ``b * P + p`` of every node in the padded (B, P) layout.
        num_patches: B.
        slots: P.
    """

    adjacency: torch.Tensor
    batch: torch.Tensor
    node_slot: torch.Tensor
    num_patches: int
    slots: int


def normalized_edge_weights(dst: torch.Tensor, src: torch.Tensor, weight: torch.Tensor, num_nodes: int) -> torch.Tensor:
    """PyG ``gcn_norm`` without self loops: the value d_j^-1/2 e(j->i) d_i^-1/2 of every edge.

    Args:
        dst, src: (E,) int64 target i and source j of every edge j -> i.
        weight: (E,) edge weights e(j -> i).
        num_nodes: V.

    Returns:
        (E,) normalised weights; d is the in-degree (sum of the weights into a node), and an edge
        touching a node of degree 0 gets 0.
    """
    deg = torch.zeros(num_nodes, dtype=weight.dtype, device=weight.device).index_add_(0, dst, weight)
    inv_sqrt = deg.pow(-0.5).masked_fill_(deg == 0, 0.0)
    return inv_sqrt[dst] * weight * inv_sqrt[src]


def normalized_adjacency(edge_index: torch.Tensor, edge_weight: torch.Tensor, num_nodes: int) -> torch.Tensor:
    """The normalised adjacency Â of any weighted directed graph, as a sparse CSR matrix.

    Args:
        edge_index: (2, E) int64, row 0 the source j, row 1 the target i.
        edge_weight: (E,) edge weights e(j -> i).
        num_nodes: V.

    Returns:
        (V, V) sparse CSR Â with Â[i, j] = :func:`normalized_edge_weights`; duplicate edges add up.
        Patch graphs are built by :func:`build_patch_graph` with the same normalisation.
    """
    src, dst = edge_index[0], edge_index[1]
    values = normalized_edge_weights(dst, src, edge_weight, num_nodes)
    adj = torch.sparse_coo_tensor(torch.stack([dst, src]), values, (num_nodes, num_nodes), check_invariants=False).coalesce()
    with quiet_sparse_csr():
        return adj.to_sparse_csr()


def _edge_radius(nearest2: torch.Tensor, mask: torch.Tensor, edge_factor: float) -> torch.Tensor:
    """Edge radius r of each patch: ``edge_factor`` times the median nearest-neighbour distance.

    Args:
        nearest2: (B, P) squared distance of every node to its nearest other node in its patch
            (inf where it has none; any value in masked slots).
        mask: (B, P) bool validity.

    Returns:
        (B,) r in the positions' units; 0 for patches of fewer than 2 nodes.
    """
    counts = mask.sum(dim=1)
    masked = nearest2.masked_fill(~mask, float("inf"))  # masked slots sort last
    if masked.device.type == "cpu":  # numpy sorts these short rows 50x faster than torch (measured)
        ranked = torch.from_numpy(np.sort(masked.numpy(), axis=1))
    else:
        ranked = torch.sort(masked, dim=1).values
    spacing = ranked.gather(1, ((counts - 1).clamp(min=0) // 2)[:, None])[:, 0].sqrt()
    r = torch.where(counts > 1, edge_factor * spacing, torch.zeros_like(spacing))
    return r.nan_to_num(0.0, posinf=0.0)


def _assemble_graph(row: torch.Tensor, col: torch.Tensor, dist2: torch.Tensor, r_row: torch.Tensor,
                   mask: torch.Tensor) -> PatchGraph:
    """Weight edges r / (r + d), normalise symmetrically and pack a block-diagonal CSR matrix.

    Args:
        row, col: (E,) int64 node ids (0..V-1, valid nodes in row-major (patch, slot) order) of
            every directed edge; ``row`` must be sorted (ascending).
        dist2: (E,) squared edge lengths; r_row: (E,) edge radius of each edge's patch.
        mask: (B, P) bool validity of the padded layout.
    """
    b, p = mask.shape
    weight = r_row / (r_row + dist2.sqrt())
    num_nodes = int(mask.sum())
    values = normalized_edge_weights(row, col, weight, num_nodes)  # symmetric graph: row is the target
    crow = torch.zeros(num_nodes + 1, dtype=torch.int64, device=mask.device)
    crow[1:] = torch.cumsum(torch.bincount(row, minlength=num_nodes), 0)
    with quiet_sparse_csr():
        adj = torch.sparse_csr_tensor(crow, col, values, (num_nodes, num_nodes), check_invariants=False)
    node_slot = mask.reshape(-1).nonzero(as_tuple=True)[0]
    return PatchGraph(adjacency=adj, batch=node_slot // p, node_slot=node_slot, num_patches=b, slots=p)


def _patch_edges(xyz: torch.Tensor, mask: torch.Tensor, edge_factor: float, dist2: torch.Tensor, near: torch.Tensor):
    """Every radius edge of every patch of one chunk, from all pairwise distances.

    Args:
        xyz, mask: (b, P, 3) positions and (b, P) validity of the chunk.
        dist2, near: (>= b, P, P) float and bool scratch buffers, reused between chunks so the
            large blocks are not allocated (and page-faulted) again for every chunk.

    Returns:
        (row, col, dist2, r): (E,) int64 flat slots ``patch * P + j`` and ``patch * P + k`` of
        every edge j-k, sorted by (patch, j, k); (E,) squared lengths; (E,) the edge radius of
        each edge's patch.
    """
    b, p, _ = xyz.shape
    dist2, near = dist2[:b], near[:b]
    # Masked slots are moved far apart (beyond any radius) instead of masking the (B, P, P) block.
    far = (torch.arange(p, device=xyz.device, dtype=xyz.dtype) * 10.0 + 10.0)[None, :, None]
    pos = torch.where(mask[..., None], xyz, far)
    sq = (pos * pos).sum(dim=2)  # (b, P)
    # Squared distances by one batched product; square roots are taken on edges only. Rounding
    # can leave them slightly negative: they are clamped to 0 on the nearest distances and the
    # edges only, which gives the same numbers as clamping the whole block.
    cpu = xyz.device.type == "cpu"
    if cpu:  # numpy does the block passes (add, lt, nonzero, take) 2-7x faster than torch (measured)
        np.add(sq.numpy()[:, :, None], sq.numpy()[:, None, :], out=dist2.numpy())
    else:
        torch.add(sq[:, :, None], sq[:, None, :], out=dist2)
    dist2.baddbmm_(pos, pos.transpose(1, 2), alpha=-2.0)
    dist2.diagonal(dim1=1, dim2=2).fill_(float("inf"))
    r = _edge_radius(dist2.amin(dim=2).clamp_(min=0.0), mask, edge_factor)
    r2 = r * r
    # d < r on clamped distances is d < r^2 on raw ones, except for r = 0 (no edges at all).
    threshold = torch.where(r2 > 0, r2, float("-inf"))[:, None, None]
    if cpu:
        np.less(dist2.numpy(), threshold.numpy(), out=near.numpy())
        flat = np.flatnonzero(near.numpy())  # row-major: sorted by (patch, j, k)
        row = flat // p  # patch * P + j
        col = row - row % p + (flat - row * p)  # patch * P + k
        d2 = np.take(dist2.numpy().reshape(-1), flat)
        edge_r = np.take(r.numpy(), row // p)
        return tuple(torch.from_numpy(a) for a in (row, col, d2, edge_r))
    torch.lt(dist2, threshold, out=near)
    flat = near.view(-1).nonzero()[:, 0]
    row = flat // p
    col = row - row % p + (flat - row * p)
    return row, col, dist2.view(-1)[flat], r[row // p]


def build_patch_graph(xyz: torch.Tensor, mask: torch.Tensor, edge_factor: float) -> PatchGraph:
    """Radius graph of every patch, batched block-diagonally over valid nodes.

    The edge radius of a patch is ``edge_factor`` times the median nearest-neighbour distance of
    its valid nodes, so it follows the point resolution; an edge j-k (j != k) exists when
    ||p_j - p_k|| < r and weighs r / (r + ||p_j - p_k||). The graph is symmetric, so the
    normalised matrix is built straight in CSR form (no coalescing pass).

    Args:
        xyz: (B, P, 3) float32 canonical positions.
        mask: (B, P) bool validity.
        edge_factor: r in units of the median spacing.

    Returns:
        PatchGraph over the V = mask.sum() valid nodes.
    """
    b, p, _ = xyz.shape
    # Chunks of a few patches keep the (chunk, P, P) distance block in cache: 1.6-1.8x faster
    # than one block for the whole batch, with the same result.
    chunk = _CHUNK if xyz.device.type == "cpu" else _CHUNK_GPU
    dist2 = torch.empty((min(b, chunk), p, p), dtype=xyz.dtype, device=xyz.device)
    near = torch.empty((min(b, chunk), p, p), dtype=torch.bool, device=xyz.device)
    starts = range(0, b, chunk)
    parts = [_patch_edges(xyz[s:s + chunk], mask[s:s + chunk], edge_factor, dist2, near) for s in starts]
    row, col = (torch.cat([part[i] + s * p for part, s in zip(parts, starts)]) for i in (0, 1))
    d2, edge_r = torch.cat([part[2] for part in parts]).clamp_(min=0.0), torch.cat([part[3] for part in parts])
    compact = torch.cumsum(mask.reshape(-1), 0) - 1  # flat slot -> node id
    if xyz.device.type == "cpu":  # numpy's gathers are about 2x faster than torch indexing here
        row, col = (torch.from_numpy(np.take(compact.numpy(), a.numpy())) for a in (row, col))
        return _assemble_graph(row, col, d2, edge_r, mask)
    return _assemble_graph(compact[row], compact[col], d2, edge_r, mask)
