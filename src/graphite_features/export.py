"""Export a model to ONNX: the network and its patch graph in one file that runs without this package.

The exported graph takes what :meth:`~graphite_features.GraphiteExtractor.patch_inputs` returns
for a batch of B patches of P member slots, canonical node features ``features`` (B, P, 6) float32
and the validity ``mask`` (B, P) bool, and returns ``descriptors`` (B, D) float32 of unit length
(with ``keypoints=True`` also ``values`` (B, P) and ``scores`` (B,)). It builds each patch's radius
graph itself, as a dense (P, P) normalised adjacency per patch, so every product is an ordinary
batched matrix product: the sparse products of the plain path have no ONNX operator. The dense
graph gives the plain path's descriptors to float rounding (well under 1e-5).

The file's metadata (``metadata_props``) holds the model's name, version, card fields and
settings (patch radius in voxels and point spacings, members, frame and sampling rule), which a
program that cuts its own patches needs.
"""

from __future__ import annotations

import json
import os
import warnings
from pathlib import Path

import torch
from torch import nn
from torch.nn import functional as F

from .errors import InvalidArgumentError
from .network import GraphiteNet, azimuth_invariant_features
from .weights import LEGACY_SETTINGS, load_weights, settings_from_metadata

#: ONNX operator set of exported files (onnxruntime 1.17 and newer run it).
OPSET = 17
#: Export formats :func:`export_model` writes.
FORMATS = ("onnx",)


def _fused_dot(pos: torch.Tensor) -> torch.Tensor:
    """Every pair's dot product (B, P, P) as a float32 matrix product rounds it: x x' first, then
    y y' and z z' each added by a fused multiply-add (emulated in float64, where the products are
    exact), so that edges at the threshold distance fall as they do in the plain path's product."""
    p = pos.double()
    terms = p[:, :, None, :] * p[:, None, :, :]  # (B, P, P, 3), exact
    dot = terms[..., 0].float().double()
    dot = (dot + terms[..., 1]).float().double()
    return (dot + terms[..., 2]).float()


def _sqrt(x: torch.Tensor) -> torch.Tensor:
    """Square root rounded as float32's correctly rounded one, through float64 (whose rounding to
    float32 then cannot differ): some runtimes' float32 square roots are an ulp off, which moves
    edges that lie at the threshold."""
    return x.double().sqrt().float()


def dense_normalized_adjacency(xyz: torch.Tensor, mask: torch.Tensor, edge_factor: float) -> torch.Tensor:
    """The normalised adjacency D^-1/2 A D^-1/2 of every patch graph, dense.

    The same rule as :func:`~graphite_features.graph.build_patch_graph`: an edge j-k (j != k) joins
    valid nodes closer than r, ``edge_factor`` times the patch's median nearest-neighbour distance,
    and weighs r / (r + d); masked slots have no edges.

    Shape:
        xyz: (B, P, 3) canonical positions; mask: (B, P) bool. Returns (B, P, P), rows and columns
        of masked slots zero.
    """
    p = xyz.shape[1]
    far = (torch.arange(p, dtype=xyz.dtype, device=xyz.device) * 10.0 + 10.0)[None, :, None]
    pos = torch.where(mask[..., None], xyz, far)  # masked slots far apart, beyond any edge radius
    sq = pos[..., 0] * pos[..., 0] + pos[..., 1] * pos[..., 1] + pos[..., 2] * pos[..., 2]  # in this order, as torch sums
    dist2 = (sq[:, :, None] + sq[:, None, :]) - 2.0 * _fused_dot(pos)
    eye = torch.eye(p, dtype=xyz.dtype, device=xyz.device)[None] > 0  # a float identity: ONNX has no boolean EyeLike
    dist2 = dist2.masked_fill(eye, float("inf"))
    nearest2 = dist2.amin(dim=2).clamp(min=0.0).masked_fill(~mask, float("inf"))
    counts = mask.sum(dim=1)
    ranked = torch.sort(nearest2, dim=1).values
    spacing = _sqrt(ranked.gather(1, ((counts - 1).clamp(min=0) // 2)[:, None])[:, 0])
    r = torch.where(counts > 1, edge_factor * spacing, torch.zeros_like(spacing))
    r = torch.where(torch.isfinite(r), r, torch.zeros_like(r))[:, None, None]
    near = (dist2 < r * r) & (r > 0)
    weight = torch.where(near, r / (r + _sqrt(dist2.clamp(min=0.0))), torch.zeros_like(dist2))
    degree = weight.sum(dim=2)
    inv_sqrt = torch.where(degree > 0, degree.clamp(min=1e-30).rsqrt(), torch.zeros_like(degree))
    return inv_sqrt[:, :, None] * weight * inv_sqrt[:, None, :]


def _tag_dense(x: torch.Tensor, adjacency: torch.Tensor, layer: nn.Module) -> torch.Tensor:
    """A :class:`~graphite_features.nn.TAGConv` layer on padded nodes: x (B, P, F_in) -> (B, P, F_out)."""
    hop, out = x, x @ layer.lins[0].weight.T
    for lin in layer.lins[1:]:
        hop = torch.bmm(adjacency, hop)
        out = out + hop @ lin.weight.T
    return out if layer.bias is None else out + layer.bias


class DensePatchNetwork(nn.Module):
    """A :class:`~graphite_features.network.GraphiteNet` on padded patches with dense patch graphs.

    Args:
        net: the network (its weights are shared, not copied).
        keypoints: also return the keypoint values and the scores.

    Shape:
        forward(features (B, P, 6) float32, mask (B, P) bool) -> descriptors (B, D), and with
        ``keypoints`` values (B, P) (0 in masked slots) and scores (B,).
    """

    def __init__(self, net: GraphiteNet, keypoints: bool = False) -> None:
        super().__init__()
        self.net, self.keypoints = net, keypoints

    def forward(self, features: torch.Tensor, mask: torch.Tensor):
        net, slope = self.net, self.net.config.negative_slope
        adjacency = dense_normalized_adjacency(features[..., :3], mask, net.graph_config.edge_factor)
        h = azimuth_invariant_features(features) if net.graph_config.frame == "axial" else features
        h = h * mask[..., None].to(h.dtype)
        for layer in net.trunk:
            h = F.leaky_relu(_tag_dense(h, adjacency, layer), slope)
        pooled = h.masked_fill(~mask[..., None], float("-inf")).amax(dim=1)
        descriptors = F.normalize(net.descriptor_head(pooled), dim=1)
        if not self.keypoints:
            return descriptors
        score_in, last = h, len(net.keypoint) - 1
        for i, layer in enumerate(net.keypoint):
            h = _tag_dense(h, adjacency, layer)
            if i < last:
                h = F.leaky_relu(h, slope)
            if i == net.config.score_layer:
                score_in = h
        values = torch.sigmoid(h[..., 0]) * mask.to(h.dtype)
        scores = torch.sigmoid(net.score_head(score_in.masked_fill(~mask[..., None], float("-inf")).amax(dim=1))[:, 0])
        return descriptors, values, scores


def export_model(path: str | os.PathLike, weights=None, *, fmt: str = "onnx", keypoints: bool = False,
                 patch_size: int | None = None) -> Path:
    """Write a model as a file that runs without this package (ONNX: onnxruntime and others).

    Args:
        path: the file to write (``.onnx``); its folder must exist.
        weights: a bundled model's name, a weights file, or a
            :class:`~graphite_features.network.GraphiteNet` (None: the default model).
        fmt: ``"onnx"`` (:data:`FORMATS`).
        keypoints: also output the keypoint values and scores (default: descriptors only, what
            matching needs).
        patch_size: the member slots P of the example batch the graph is traced with (None: the
            model's); the file takes any B and P.

    Returns:
        The path written.

    Raises:
        InvalidArgumentError: an unknown format, a missing folder.
        WeightsError: a missing or corrupt weights file.
    """
    if fmt not in FORMATS:
        raise InvalidArgumentError(f"export format must be one of {FORMATS}, got {fmt!r}")
    path = Path(path)
    if not path.parent.is_dir():
        raise InvalidArgumentError(f"cannot write {str(path)!r}: folder {str(path.parent)!r} does not exist")
    if isinstance(weights, GraphiteNet):
        net, metadata = weights, {}
    else:
        net, metadata = load_weights(weights)
    settings = settings_from_metadata(metadata) if metadata else LEGACY_SETTINGS
    module = DensePatchNetwork(net.cpu().eval(), keypoints=keypoints).eval()
    p = int(patch_size or settings.patch_size)
    example = (torch.zeros(2, p, 6), torch.ones(2, p, dtype=torch.bool))
    outputs = ["descriptors", "values", "scores"] if keypoints else ["descriptors"]
    axes = {"features": {0: "patches", 1: "slots"}, "mask": {0: "patches", 1: "slots"}, "descriptors": {0: "patches"},
            "values": {0: "patches", 1: "slots"}, "scores": {0: "patches"}}
    with torch.no_grad(), warnings.catch_warnings():
        # torch's TorchScript-based exporter: seconds, against a minute for the dynamo one, and no onnxscript needed
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(module, example, str(path), input_names=["features", "mask"], output_names=outputs,
                          dynamic_axes={k: v for k, v in axes.items() if k in outputs + ["features", "mask"]},
                          opset_version=OPSET, dynamo=False)
    _write_metadata(path, _export_metadata(net, metadata, settings))
    return path


def _export_metadata(net: GraphiteNet, metadata: dict, settings) -> dict[str, str]:
    model = metadata.get("model", {})
    return {
        "graphite.model": json.dumps(model),
        "graphite.settings": json.dumps({**settings.to_dict(), "frame": net.graph_config.frame,
                                         "sampling": net.graph_config.sampling, "edge_factor": net.graph_config.edge_factor}),
        "graphite.inputs": "features (B, P, 6) float32: member positions relative to the seed in the patch frame, divided by "
                           "the patch radius, and unit normals in that frame with non-negative z; mask (B, P) bool, slot 0 "
                           "the seed; masked slots zero",
    }


def _write_metadata(path: Path, entries: dict[str, str]) -> None:
    """Add ``entries`` to the ONNX file's ``metadata_props`` (needs the ``onnx`` package, which the exporter uses)."""
    try:
        import onnx
    except ImportError:
        raise ImportError("exporting to ONNX needs the onnx package: pip install 'graphite-features[export]'") from None

    model = onnx.load(str(path))
    for key, value in entries.items():
        prop = model.metadata_props.add()
        prop.key, prop.value = key, value
    onnx.save(model, str(path))
