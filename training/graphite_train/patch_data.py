"""Padded patch arrays for training (the SDK's, shared with adaptation), and the per-node keypoint targets of stage 1.

Training patches go through exactly the inference path (gather_patches, canonical_node_features,
build_patch_graph), so the network sees the same inputs when trained and when used.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import shortest_path

from graphite_features.adapt.pairs import PatchArrays, cut_patches
from graphite_features.graph import build_patch_graph

__all__ = ["PatchArrays", "cut_patches", "hop_targets"]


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
