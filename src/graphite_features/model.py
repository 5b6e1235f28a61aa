"""GraphiteNet: one graph network with three outputs (descriptor, per-node keypoint values, score).

The core takes tensors only and knows nothing of Open3D.
Activations (the paper does not name them): LeakyReLU(0.2) after every hidden layer; a sigmoid
on the per-node keypoint values and on the score, so both lie in [0, 1] like their targets.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn
from torch.nn import functional as F
from torch.profiler import record_function

from .config import GraphConfig, ModelConfig
from .graph import PatchGraph, build_patch_graph
from .nn import TAGConv


class NetOutput(NamedTuple):
    """Outputs for a batch of B patches over V nodes.

    descriptors: (B, D) float32 unit norm. values: (V,) float32 in [0, 1] keypoint values.
    scores: (B,) float32 in [0, 1] saliency. values and scores are None when only the
    descriptor was asked for.
    """

    descriptors: torch.Tensor
    values: torch.Tensor
    scores: torch.Tensor


def scatter_max(h: torch.Tensor, batch: torch.Tensor, num_groups: int) -> torch.Tensor:
    """Per-group maximum of rows. h: (V, F), batch: (V,) in [0, B) -> (B, F)."""
    out = h.new_zeros(num_groups, h.shape[1])
    return out.scatter_reduce(0, batch[:, None].expand_as(h), h, reduce="amax", include_self=False)


def azimuth_invariant_features(feats: torch.Tensor) -> torch.Tensor:
    """The network inputs of ``"axial"`` frames: functions of the canonical features that no rotation about z changes.

    Shape: feats (..., 6) canonical node features (x, y, z, a, b, c): position in patch radii and
    unit normal, in the patch frame. Returns (..., 6): radial distance from the z axis rho,
    height z, distance |p|, the normal's radial component (a x + b y) / rho, its azimuthal
    component (x b - y a) / rho, and its z component c. Points on the axis get 0 for the two
    normal components; zero rows (masked slots) stay zero.
    """
    x, y, z, a, b, c = feats.unbind(-1)
    rho = torch.sqrt(x * x + y * y)
    safe = rho.clamp_min(1e-6)
    dist = torch.sqrt(rho * rho + z * z)
    return torch.stack([rho, z, dist, (a * x + b * y) / safe, (x * b - y * a) / safe, c], dim=-1)


class GraphiteNet(nn.Module):
    """TAG layers 1-3 (trunk) -> descriptor head; layers 4-6 -> keypoint values; layer 5 -> score.

    Args:
        config: architecture sizes (defaults: METHOD.md's 6->8->16->32 and 32->16->8->1).
        graph: the patch-graph rule (edge radius) the network runs on; travels with its weights.
    """

    def __init__(self, config: ModelConfig | None = None, graph: GraphConfig | None = None) -> None:
        super().__init__()
        self.config = config or ModelConfig()
        self.graph_config = graph or GraphConfig()
        c = self.config
        widths = [c.in_features]
        self.trunk = nn.ModuleList()
        for out, k in c.trunk:
            self.trunk.append(TAGConv(widths[-1], out, K=k))
            widths.append(out)
        self.keypoint = nn.ModuleList()
        for out, k in c.keypoint:
            self.keypoint.append(TAGConv(widths[-1], out, K=k))
            widths.append(out)
        trunk_width = c.trunk[-1][0]
        self.descriptor_head = nn.Sequential(
            nn.Linear(trunk_width, c.descriptor_hidden), nn.LeakyReLU(c.negative_slope),
            nn.Linear(c.descriptor_hidden, c.descriptor_dim),
        )
        self.score_head = nn.Linear(c.keypoint[c.score_layer][0], 1)

    def forward(self, x: torch.Tensor, graph: PatchGraph, keypoints: bool = True) -> NetOutput:
        """x: (V, F_in) node features of ``graph``'s valid nodes.

        ``keypoints=False`` skips layers 4-6 and the score head (about half the network's work) and
        returns values and scores as None; the descriptors are the same.
        """
        slope = self.config.negative_slope
        adj, batch, b = graph.adjacency, graph.batch, graph.num_patches
        h = x
        for layer in self.trunk:
            h = F.leaky_relu(layer(h, adj), slope, inplace=True)
        desc = F.normalize(self.descriptor_head(scatter_max(h, batch, b)), dim=1)  # (B, D)
        if not keypoints:
            return NetOutput(desc, None, None)
        with record_function("graphite.network.keypoint_branch"):
            score_in = None
            last = len(self.keypoint) - 1
            for i, layer in enumerate(self.keypoint):
                h = layer(h, adj)
                if i < last:
                    h = F.leaky_relu(h, slope, inplace=True)
                if i == self.config.score_layer:
                    score_in = h
            values = torch.sigmoid(h[:, 0])  # (V,)
            scores = torch.sigmoid(self.score_head(scatter_max(score_in, batch, b))[:, 0])  # (B,)
        return NetOutput(desc, values, scores)

    def forward_patches(self, feats: torch.Tensor, mask: torch.Tensor, keypoints: bool = True) -> NetOutput:
        """Run on padded patches: builds their graph, returns values in the padded layout.

        Shape:
            feats: (B, P, F_in) canonical node features; mask: (B, P) bool validity.
            Returns descriptors (B, D), values (B, P) (0 in masked slots), scores (B,)
            (values and scores None with ``keypoints=False``).
        """
        b, p, f = feats.shape
        # Labels for torch.profiler (python -m graphite_bench.speed --profile); free otherwise.
        with record_function("graphite.graph"):
            graph = build_patch_graph(feats[..., :3], mask, self.graph_config.edge_factor)
        if self.graph_config.frame == "axial":
            feats = azimuth_invariant_features(feats)
        with record_function("graphite.network"):
            out = self(feats.reshape(b * p, f)[graph.node_slot], graph, keypoints)
        if not keypoints:
            return out
        values = out.values.new_zeros(b * p).index_put((graph.node_slot,), out.values)
        return NetOutput(out.descriptors, values.view(b, p), out.scores)
