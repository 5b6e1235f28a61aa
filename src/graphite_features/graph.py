"""Patch graphs: radius edges weighted r / (r + d), symmetric normalisation, block-diagonal batching.

A batch of B patches becomes one sparse (V, V) matrix over its V valid nodes, so each hop of
the TAG convolution is a single sparse product for the whole batch.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import torch

# torch warns once per process that CSR support is "beta"; the operations used here are stable.
warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta state")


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


def normalized_adjacency(edge_index: torch.Tensor, edge_weight: torch.Tensor, num_nodes: int) -> torch.Tensor:
    """PyG ``gcn_norm`` without self loops, as a sparse CSR matrix.

    Args:
        edge_index: (2, E) int64, row 0 the source j, row 1 the target i.
        edge_weight: (E,) edge weights e(j -> i).
        num_nodes: V.

    Returns:
        (V, V) sparse CSR Â with Â[i, j] = d_j^-1/2 e(j->i) d_i^-1/2, d the in-degree
        (0 where a degree is 0); duplicate edges add up.
    """
    src, dst = edge_index[0], edge_index[1]
    deg = torch.zeros(num_nodes, dtype=edge_weight.dtype, device=edge_weight.device)
    deg.index_add_(0, dst, edge_weight)
    inv_sqrt = deg.pow(-0.5)
    inv_sqrt[~torch.isfinite(inv_sqrt)] = 0.0
    values = inv_sqrt[src] * edge_weight * inv_sqrt[dst]
    adj = torch.sparse_coo_tensor(torch.stack([dst, src]), values, (num_nodes, num_nodes), check_invariants=False).coalesce()
    return adj.to_sparse_csr()


def build_patch_graph(xyz: torch.Tensor, mask: torch.Tensor, edge_factor: float) -> PatchGraph:
    """Radius graph of every patch, batched block-diagonally over valid nodes.

    The edge radius of a patch is ``edge_factor`` times the median nearest-neighbour distance of
    its valid nodes, so it follows the point resolution; an edge j-k exists when
    0 < ||p_j - p_k|| < r and weighs r / (r + ||p_j - p_k||). The graph is symmetric, so the
    normalised matrix is built straight in CSR form (no coalescing pass).

    Args:
        xyz: (B, P, 3) float32 canonical positions.
        mask: (B, P) bool validity.
        edge_factor: r in units of the median spacing.

    Returns:
        PatchGraph over the V = mask.sum() valid nodes.
    """
    b, p, _ = xyz.shape
    # Masked slots are moved far apart (beyond any radius) instead of masking the (B, P, P) block.
    far = (torch.arange(p, device=xyz.device, dtype=xyz.dtype) * 10.0 + 10.0)[None, :, None]
    pos = torch.where(mask[..., None], xyz, far)
    sq = (pos * pos).sum(dim=2)  # (B, P)
    # Squared distances by one batched product; square roots are taken on edges only.
    dist2 = torch.baddbmm(sq[:, :, None] + sq[:, None, :], pos, pos.transpose(1, 2), alpha=-2.0).clamp_(min=0.0)
    dist2.diagonal(dim1=1, dim2=2).fill_(float("inf"))
    nearest2 = dist2.min(dim=2).values  # (B, P)
    counts = mask.sum(dim=1)
    # Median over each patch's valid nodes: masked slots sort last.
    ranked = torch.sort(nearest2.masked_fill(~mask, float("inf")), dim=1).values
    spacing = ranked.gather(1, ((counts - 1).clamp(min=0) // 2)[:, None])[:, 0].sqrt()
    r = torch.where(counts > 1, edge_factor * spacing, torch.zeros_like(spacing))
    r = r.nan_to_num(0.0, posinf=0.0)
    edges = dist2 < (r * r)[:, None, None]
    bb, jj, kk = edges.nonzero(as_tuple=True)  # row-major: sorted by (patch, row node)
    d = dist2[bb, jj, kk].sqrt()
    rr = r[bb]
    weight = rr / (rr + d)
    flat = mask.reshape(-1)
    compact = torch.cumsum(flat, 0) - 1  # flat slot -> node id
    row = compact[bb * p + jj]
    col = compact[bb * p + kk]
    num_nodes = int(counts.sum())
    deg = torch.zeros(num_nodes, dtype=weight.dtype, device=xyz.device).index_add_(0, row, weight)
    inv_sqrt = deg.pow(-0.5).masked_fill_(deg == 0, 0.0)
    values = inv_sqrt[row] * weight * inv_sqrt[col]
    crow = torch.zeros(num_nodes + 1, dtype=torch.int64, device=xyz.device)
    crow[1:] = torch.cumsum(torch.bincount(row, minlength=num_nodes), 0)
    adj = torch.sparse_csr_tensor(crow, col, values, (num_nodes, num_nodes), check_invariants=False)
    node_slot = flat.nonzero(as_tuple=True)[0]
    return PatchGraph(adjacency=adj, batch=node_slot // p, node_slot=node_slot, num_patches=b, slots=p)
