"""Topology Adaptive Graph Convolution (Du et al.), written by hand with sparse products.

Computes exactly what ``torch_geometric.nn.TAGConv`` computes (normalize=True):
``out = x W_0^T + sum_{k=1..K} (Â^k x) W_k^T + b`` with Â the normalised adjacency built by
:func:`graphite_features.graph.normalized_edge_weights` (patch graphs come from
:func:`graphite_features.graph.build_patch_graph`). Parameter names match PyG
(``lins.{k}.weight``, ``bias``) so one state dict loads into both.
"""

from __future__ import annotations

import math

import torch
from torch import nn


def _propagate(adjacency: torch.Tensor, h: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
    """One hop, ``adjacency @ h`` (+ ``out``): sparse (V, V) Â on dense (V, F) ``h``."""
    if out is None:
        return torch.sparse.mm(adjacency, h)
    return torch.addmm(out, adjacency, h)


def tag_conv(x: torch.Tensor, adjacency: torch.Tensor, weights: list[torch.Tensor], bias: torch.Tensor | None = None) -> torch.Tensor:
    """Functional TAG convolution.

    Shape:
        x: (V, F_in); adjacency: sparse (V, V) Â; weights: K + 1 tensors (F_out, F_in);
        bias: (F_out,) or None; output: (V, F_out).

    When F_out < F_in the polynomial is evaluated in Horner form,
    ``x W_0^T + Â(x W_1^T + Â(x W_2^T + ...))``, so every sparse product carries the narrower
    width; both orders are the same polynomial in Â.
    """
    f_out, f_in = weights[0].shape
    k = len(weights) - 1
    if f_out < f_in:
        # x W_k^T for every k by one batched product, each (V, F_out) block contiguous.
        xw = torch.matmul(x, torch.stack(weights).transpose(1, 2))  # (K + 1, V, F_out)
        out = xw[k]
        for j in range(k - 1, -1, -1):
            out = _propagate(adjacency, out, xw[j])  # xw[j] + Â out
    else:
        out = x @ weights[0].T
        hop = x
        for j in range(1, k + 1):
            hop = _propagate(adjacency, hop)  # Â^j x, (V, F_in)
            out = out.addmm_(hop, weights[j].T)
    if bias is not None:
        out = out.add_(bias)  # out is always a fresh tensor here
    return out


class TAGConv(nn.Module):
    """TAG convolution layer with K hops.

    Args:
        in_channels: F_in. out_channels: F_out. K: number of hops (>= 1).

    Shape:
        forward(x (V, F_in), adjacency sparse (V, V)) -> (V, F_out).
    """

    def __init__(self, in_channels: int, out_channels: int, K: int = 3, bias: bool = True) -> None:
        super().__init__()
        self.in_channels, self.out_channels, self.K = in_channels, out_channels, K
        self.lins = nn.ModuleList(nn.Linear(in_channels, out_channels, bias=False) for _ in range(K + 1))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Kaiming-uniform (a = sqrt(5)) weights, zero bias, as PyG."""
        for lin in self.lins:
            nn.init.kaiming_uniform_(lin.weight, a=math.sqrt(5))
        if self.bias is not None:
            nn.init.zeros_(self.bias)

    def forward(self, x: torch.Tensor, adjacency: torch.Tensor) -> torch.Tensor:
        return tag_conv(x, adjacency, [lin.weight for lin in self.lins], self.bias)

    def extra_repr(self) -> str:
        return f"{self.in_channels}, {self.out_channels}, K={self.K}"
