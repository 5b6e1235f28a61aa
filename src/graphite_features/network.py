"""GraphiteNet, the network: one graph network with three outputs (descriptor, per-node keypoint values, score).

Also its two configurations, which travel inside weights files: :class:`ModelConfig` (the layer
sizes) and :class:`GraphConfig` (the patch-graph rule: members, frame, edges). The core takes
tensors only and knows nothing of Open3D.
Activations (the paper does not name them): LeakyReLU(0.2) after every hidden layer; a sigmoid
on the per-node keypoint values and on the score, so both lie in [0, 1] like their targets.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import nn
from torch.nn import functional as F
from torch.profiler import record_function

from .errors import InvalidArgumentError, check_positive, check_positive_int, from_fields
from .graph import PatchGraph, build_patch_graph
from .nn import TAGConv

#: Local-reference-frame rules (see :func:`graphite_features.patches.local_reference_frames`).
FRAMES = ("shot", "toldi", "axial")
#: Patch-member rules (see :func:`graphite_features.patches.gather_patches`).
SAMPLINGS = ("nearest", "spread")


@dataclass(frozen=True)
class GraphConfig:
    """The input rules the network was trained with (patch members, frame, graph); saved inside weights files.

    Attributes:
        edge_factor: graph edges join points closer than ``edge_factor`` times the patch's
            median nearest-neighbour spacing ("r follows the point resolution").
        frame: the patches' local reference frame, one of :data:`FRAMES`: ``"shot"`` (both
            axes from the weighted covariance, signs by majority vote; files without the field)
            or ``"toldi"`` (z from the covariance, x from the height-weighted projections), or
            ``"axial"`` (z as ``"toldi"``, no x: the network sees only features that no rotation
            about z changes, see :func:`~graphite_features.network.azimuth_invariant_features`).
        sampling: how a patch's ``num_points`` members are chosen, one of :data:`SAMPLINGS`:
            ``"nearest"`` (the nearest inside the radius; files without the field) or ``"spread"``
            (spread over the whole ball, so dense clouds keep the radius's support).
    """

    edge_factor: float = 2.0
    frame: str = "shot"
    sampling: str = "nearest"

    def __post_init__(self) -> None:
        check_positive("GraphConfig.edge_factor", self.edge_factor)
        if self.frame not in FRAMES:
            raise InvalidArgumentError(f"GraphConfig.frame must be one of {FRAMES}, got {self.frame!r}")
        if self.sampling not in SAMPLINGS:
            raise InvalidArgumentError(f"GraphConfig.sampling must be one of {SAMPLINGS}, got {self.sampling!r}")

    def to_dict(self) -> dict:
        """Plain-Python form for saving in a weights file."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> GraphConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise InvalidArgumentError."""
        return from_fields(cls, d)


@dataclass(frozen=True)
class ModelConfig:
    """Architecture of :class:`GraphiteNet`; saved inside weights files.

    Attributes:
        in_features: node features (x, y, z, a, b, c) = 6.
        trunk: (out_features, K) of TAG layers 1-3; the last width feeds the descriptor head.
        keypoint: (out_features, K) of TAG layers 4-6; the last must have width 1.
        score_layer: index in ``keypoint`` whose output feeds the score head (layer 5 -> 1).
        descriptor_hidden: hidden width of the descriptor MLP.
        descriptor_dim: descriptor length l (32).
        negative_slope: slope of the LeakyReLU used after every hidden layer.
    """

    in_features: int = 6
    trunk: tuple[tuple[int, int], ...] = ((8, 1), (16, 2), (32, 3))
    keypoint: tuple[tuple[int, int], ...] = ((16, 3), (8, 2), (1, 1))
    score_layer: int = 1
    descriptor_hidden: int = 64
    descriptor_dim: int = 32
    negative_slope: float = 0.2

    def __post_init__(self) -> None:
        object.__setattr__(self, "trunk", tuple(tuple(int(v) for v in t) for t in self.trunk))
        object.__setattr__(self, "keypoint", tuple(tuple(int(v) for v in t) for t in self.keypoint))
        for name, layers in (("trunk", self.trunk), ("keypoint", self.keypoint)):
            if not layers or any(len(t) != 2 or t[0] < 1 or t[1] < 1 for t in layers):
                raise InvalidArgumentError(f"ModelConfig.{name} must be non-empty (out_features>=1, K>=1) pairs, got {layers}")
        if self.keypoint[-1][0] != 1:
            raise InvalidArgumentError(f"ModelConfig.keypoint must end with width 1, got {self.keypoint}")
        if not 0 <= self.score_layer < len(self.keypoint) - 1:
            raise InvalidArgumentError(f"ModelConfig.score_layer must index a hidden keypoint layer, got {self.score_layer}")
        check_positive_int("ModelConfig.in_features", self.in_features)
        check_positive_int("ModelConfig.descriptor_hidden", self.descriptor_hidden)
        check_positive_int("ModelConfig.descriptor_dim", self.descriptor_dim)

    def to_dict(self) -> dict:
        """Plain-Python form (lists and numbers) for saving in a weights file."""
        d = dataclasses.asdict(self)
        d["trunk"] = [list(t) for t in self.trunk]
        d["keypoint"] = [list(t) for t in self.keypoint]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> ModelConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise InvalidArgumentError."""
        return from_fields(cls, d)


class NetOutput(NamedTuple):
    """Outputs for a batch of B patches over V nodes.

    descriptors: (B, D) float32 unit norm. values: (V,) float32 in [0, 1] keypoint values.
    scores: (B,) float32 in [0, 1], the score head's output (curvature-like; it does not predict matching). values and scores are None when only the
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
        config: architecture sizes (defaults: the paper's 6->8->16->32 and 32->16->8->1).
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
