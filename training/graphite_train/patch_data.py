"""Padded patch arrays for training, and the per-node keypoint targets of stage 1.

Training patches go through exactly the inference path (gather_patches, canonical_node_features,
build_patch_graph), so the network sees the same inputs when trained and when used.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import shortest_path
from scipy.spatial import cKDTree

from graphite_features.graph import build_patch_graph
from graphite_features.patches import canonical_node_features, gather_patches


@dataclass
class PatchArrays:
    """S padded patches.

    Attributes:
        feats: (S, P, 6) float32 canonical node features.
        mask: (S, P) bool validity.
        index: (S, P) int64 member indices into the cloud the patches were cut from.
        frames: (S, 3, 3) float64 LRFs (columns x, y, z in the cloud's frame).
    """

    feats: np.ndarray
    mask: np.ndarray
    index: np.ndarray
    frames: np.ndarray


def cut_patches(points: np.ndarray, normals: np.ndarray, seeds: np.ndarray, radius: float, num_points: int,
                tree: cKDTree | None = None, *, frame: str = "shot", sensor: np.ndarray | None = None,
                sampling: str = "nearest") -> PatchArrays:
    """Patches around ``seeds`` of a cloud (N, 3) with unit normals (N, 3), trimmed to their widest member count.

    ``frame`` as in :func:`graphite_features.patches.canonical_node_features` and ``sampling`` as in
    ``gather_patches``. ``sensor`` (3,) is where the cloud was seen from, in its frame: ``"toldi"`` and
    ``"axial"`` patches face it (the viewpoint users give on scans); ``"shot"`` patches ignore it, as the
    bundled weights were trained.
    """
    tree = tree if tree is not None else cKDTree(points)
    p = gather_patches(tree, points, seeds, radius, num_points, sampling=sampling).take()
    feats, frames = canonical_node_features(points, normals, p, frame, None if frame == "shot" else sensor)
    return PatchArrays(feats=feats, mask=p.mask, index=p.index, frames=frames)


def hop_targets(feats: np.ndarray, mask: np.ndarray, key_slot: np.ndarray, edge_factor: float) -> np.ndarray:
    """Stage-1 node targets: 1 / (1 + hops to the keypoint node) in the patch graph, 0 if unreachable.

    Args:
        feats: (S, P, 6) canonical features (positions in [..., :3]); mask: (S, P) bool.
        key_slot: (S,) slot of each patch's keypoint node (must be valid).
        edge_factor: the graph's edge rule, as used by the network.

    Returns:
        (S, P) float32 targets (0 in masked slots); 1 at the keypoint.
    """
    s, p, _ = feats.shape
    graph = build_patch_graph(torch.from_numpy(feats[..., :3].copy()), torch.from_numpy(mask), edge_factor)
    adj = graph.adjacency
    v = adj.shape[0]
    structure = csr_matrix((np.ones(adj.values().shape[0]), adj.col_indices().numpy(), adj.crow_indices().numpy()), shape=(v, v))
    slot_to_node = np.full(s * p, -1, dtype=np.int64)
    slot_to_node[graph.node_slot.numpy()] = np.arange(v)
    sources = slot_to_node[np.arange(s) * p + key_slot]
    hops = shortest_path(structure, method="D", unweighted=True, directed=False, indices=sources)  # (S, V)
    hops_own = hops[np.arange(s)[:, None], np.clip(slot_to_node.reshape(s, p), 0, None)]  # (S, P)
    targets = np.where(np.isfinite(hops_own), 1.0 / (1.0 + hops_own), 0.0)
    return np.where(mask, targets, 0.0).astype(np.float32)
