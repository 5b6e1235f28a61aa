"""The pose graph: connected components, initial poses from a spanning tree, Open3D's global optimisation.

Each connected component of the verified edges is solved on its own, in the frame of its first
scan (input order). Initial poses compose the edges of a maximum spanning tree (by support) from
that scan; Open3D's ``global_optimization`` (Levenberg-Marquardt with the line process of Choi et
al. 2015, every edge uncertain) then spreads the loops' disagreement and prunes the edges the line
process gives up on; an edge whose pose still disagrees with the solved poses by more than the
residual threshold is dropped and the component solved again, which may split it.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import open3d as o3d
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import breadth_first_order, connected_components, minimum_spanning_tree

from .verify import Edge, Shape, relative, rms_motion

reg = o3d.pipelines.registration

#: Solve-and-drop rounds at most per component (each round drops the edges the solution disagrees with).
MAX_ROUNDS = 5


@dataclass(eq=False)
class GraphEdge:
    """An edge of the pose graph: ``transformation`` (4, 4) maps scan ``source`` into scan ``target``;
    ``information`` (6, 6) is Open3D's; ``support`` orders the spanning tree. Edges compare by identity."""

    source: int
    target: int
    transformation: np.ndarray
    information: np.ndarray
    support: int


def components(nodes: Sequence[int], edges: Sequence[Edge]) -> dict[int, int]:
    """Connected components of ``nodes`` under ``edges``: node -> component, numbered from 0 by size
    (largest first; ties: the one whose first node comes first)."""
    nodes = sorted(nodes)
    at = {n: k for k, n in enumerate(nodes)}
    rows = [at[a] for a, b in edges if a in at and b in at]
    cols = [at[b] for a, b in edges if a in at and b in at]
    graph = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(nodes), len(nodes)))
    _, labels = connected_components(graph, directed=False)
    groups: dict[int, list[int]] = {}
    for n, lab in zip(nodes, labels):
        groups.setdefault(int(lab), []).append(n)
    ordered = sorted(groups.values(), key=lambda g: (-len(g), g[0]))
    return {n: c for c, g in enumerate(ordered) for n in g}


def spanning_poses(nodes: Sequence[int], edges: Sequence[GraphEdge]) -> dict[int, np.ndarray]:
    """Poses (node -> (4, 4), into the first node's frame) composed along a maximum-support spanning tree."""
    nodes = sorted(nodes)
    at = {n: k for k, n in enumerate(nodes)}
    if len(nodes) == 1:
        return {nodes[0]: np.eye(4)}
    # minimum spanning tree of 1 / (1 + support): the best-supported edges first
    w = np.array([1.0 / (1.0 + e.support) for e in edges])
    rows, cols = [at[e.source] for e in edges], [at[e.target] for e in edges]
    tree = minimum_spanning_tree(coo_matrix((w, (rows, cols)), shape=(len(nodes),) * 2).tocsr())
    tree = tree + tree.T
    order, parent = breadth_first_order(tree, 0, directed=False, return_predecessors=True)
    by_pair = {(at[e.source], at[e.target]): e.transformation for e in edges}
    poses = {0: np.eye(4)}
    for k in order[1:]:
        p = parent[k]
        # pose_k maps k into the root's frame: pose_p @ (k -> p)
        poses[int(k)] = poses[int(p)] @ relative(by_pair, k, p)
    return {nodes[k]: P for k, P in poses.items()}


def global_optimization(graph: reg.PoseGraph, option: reg.GlobalOptimizationOption) -> None:
    """Open3D's ``global_optimization`` of ``graph`` in place (Levenberg-Marquardt, default convergence
    criteria), its per-iteration log silenced (Open3D's verbosity restored afterwards)."""
    level = o3d.utility.get_verbosity_level()
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    try:
        reg.global_optimization(graph, reg.GlobalOptimizationLevenbergMarquardt(), reg.GlobalOptimizationConvergenceCriteria(), option)
    finally:
        o3d.utility.set_verbosity_level(level)


def optimise(nodes: Sequence[int], edges: Sequence[GraphEdge], voxel: float, *, information_voxels: float,
             edge_prune_threshold: float, preference_loop_closure: float) -> tuple[dict[int, np.ndarray], list[GraphEdge]]:
    """Open3D ``global_optimization`` of one connected component; the first node stays at the identity.

    Returns:
        (node -> (4, 4) pose into the first node's frame, the edges the line process kept).
    """
    nodes = sorted(nodes)
    at = {n: k for k, n in enumerate(nodes)}
    init = spanning_poses(nodes, edges)
    graph = reg.PoseGraph()
    for n in nodes:
        graph.nodes.append(reg.PoseGraphNode(init[n]))
    for e in edges:
        graph.edges.append(reg.PoseGraphEdge(at[e.source], at[e.target], e.transformation, e.information, uncertain=True))
    option = reg.GlobalOptimizationOption(max_correspondence_distance=information_voxels * voxel, edge_prune_threshold=edge_prune_threshold,
                                          preference_loop_closure=preference_loop_closure, reference_node=0)
    if edges:
        global_optimization(graph, option)
    poses = {n: np.asarray(graph.nodes[at[n]].pose).copy() for n in nodes}
    root = np.linalg.inv(poses[nodes[0]])  # Open3D keeps the reference node; this makes it exact
    poses = {n: root @ P for n, P in poses.items()}
    left = {(nodes[e.source_node_id], nodes[e.target_node_id]) for e in graph.edges}
    return poses, [e for e in edges if (e.source, e.target) in left]


def edge_residual(edge: GraphEdge, poses: Mapping[int, np.ndarray], shapes: Mapping[int, Shape]) -> float:
    """RMS distance by which the solved poses move the edge's source scan away from where its edge puts it."""
    solved = np.linalg.inv(poses[edge.target]) @ poses[edge.source]
    return rms_motion(np.linalg.inv(edge.transformation) @ solved, shapes[edge.source])


@dataclass
class Solution:
    """The solved graph: ``poses`` (scan -> (4, 4) into its component's frame), ``component`` (scan -> number),
    ``edges`` kept, ``dropped`` (edge -> why the solve dropped it)."""

    poses: dict[int, np.ndarray]
    component: dict[int, int]
    edges: list[GraphEdge]
    dropped: dict[Edge, str]


def solve(nodes: Sequence[int], edges: Sequence[GraphEdge], shapes: Mapping[int, Shape], voxel: float, *, residual_voxels: float,
          information_voxels: float, edge_prune_threshold: float, preference_loop_closure: float,
          progress: Callable[[int], None] | None = None) -> Solution:
    """Solve every component, drop the edges its solution disagrees with, and repeat until none is dropped.

    Args:
        nodes: the scans (input positions). edges: the verified edges between them.
        shapes: scan -> :class:`~graphite_features.multiway.verify.Shape`.
        voxel: the voxel; residual_voxels: largest residual (:func:`edge_residual`) an edge keeps, in voxels.
        information_voxels, edge_prune_threshold, preference_loop_closure: :func:`optimise`'s.
        progress: called with the number of scans placed as each component is solved.
    """
    kept = list(edges)
    dropped: dict[Edge, str] = {}
    for _ in range(MAX_ROUNDS):
        comp = components(nodes, [(e.source, e.target) for e in kept])
        poses: dict[int, np.ndarray] = {}
        survivors: list[GraphEdge] = []
        changed = False
        for c in sorted(set(comp.values())):
            members = [n for n in nodes if comp[n] == c]
            inside = [e for e in kept if comp[e.source] == c]
            solved, left = optimise(members, inside, voxel, information_voxels=information_voxels,
                                    edge_prune_threshold=edge_prune_threshold, preference_loop_closure=preference_loop_closure)
            for e in inside:
                if e not in left:
                    dropped[e.source, e.target] = "pruned by the pose graph's line process"
                    changed = True
                    continue
                r = edge_residual(e, solved, shapes) / voxel
                if r > residual_voxels:
                    dropped[e.source, e.target] = f"disagrees with the solved poses by {r:.1f} voxels"
                    changed = True
                    continue
                survivors.append(e)
            poses.update(solved)
            if progress is not None:
                progress(len(members))
        kept = survivors
        if not changed:
            break
    comp = components(nodes, [(e.source, e.target) for e in kept])
    if changed:  # the last round dropped edges: place the parts it left on their own
        poses = {}
        for c in sorted(set(comp.values())):
            members = [n for n in nodes if comp[n] == c]
            inside = [e for e in kept if comp[e.source] == c]
            poses.update(optimise(members, inside, voxel, information_voxels=information_voxels, edge_prune_threshold=1e-9,
                                  preference_loop_closure=preference_loop_closure)[0])
    return Solution(poses, comp, kept, dropped)
