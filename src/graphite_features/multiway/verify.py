"""Which pairwise poses to trust: each edge's own checks, then cycle consistency over triangles.

A wrong pairwise pose is a confident one: a room turned by 180 degrees onto its symmetric twin, or
a shelf matched to the next shelf along. Its own measures can look like a right pose's, but it
does not agree with the others: around a triangle of scans a, b, c the poses a -> b -> c -> a
compose to the identity when all three are right, and to a motion of the size of the error when
one is wrong. Errors are measured as the RMS distance the motion moves a scan's points
(:func:`rms_motion`), so rotations count by the lever arm of the scan they turn.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

Edge = tuple[int, int]


@dataclass(frozen=True)
class Shape:
    """A scan's centroid (3,) and covariance (3, 3): enough to measure how far a motion moves its points."""

    centroid: np.ndarray
    covariance: np.ndarray


def rms_motion(T: np.ndarray, shape: Shape) -> float:
    """RMS distance a rigid motion T (4, 4) moves the points of a scan of this ``shape``.

    With A = R - I: mean ||A p + t||^2 = trace(A C A^T) + ||A c + t||^2 for points of centroid c and
    covariance C (exact, without the points).
    """
    A = T[:3, :3] - np.eye(3)
    moved = A @ shape.centroid + T[:3, 3]
    return float(np.sqrt(max(np.trace(A @ shape.covariance @ A.T) + moved @ moved, 0.0)))


def relative(poses: Mapping[Edge, np.ndarray], a: int, b: int) -> np.ndarray:
    """The pose mapping scan a into scan b from edges stored one way, (a, b) or (b, a)."""
    if (a, b) in poses:
        return poses[a, b]
    return np.linalg.inv(poses[b, a])


def triangle_error(poses: Mapping[Edge, np.ndarray], shapes: Mapping[int, Shape], a: int, b: int, c: int) -> float:
    """How far the loop a -> b -> c -> a fails to close: the largest RMS motion it gives any of the three scans."""
    ab, bc, ca = relative(poses, a, b), relative(poses, b, c), relative(poses, c, a)
    return max(rms_motion(ca @ bc @ ab, shapes[a]), rms_motion(ab @ ca @ bc, shapes[b]), rms_motion(bc @ ab @ ca, shapes[c]))


def triangles(edges) -> list[tuple[int, int, int]]:
    """Every triangle (a < b < c) of an undirected graph given as (u, v) pairs."""
    nbrs: dict[int, set[int]] = defaultdict(set)
    for u, v in edges:
        nbrs[u].add(v)
        nbrs[v].add(u)
    out = []
    for u, v in {(min(e), max(e)) for e in edges}:
        out += [(u, v, w) for w in sorted(nbrs[u] & nbrs[v]) if w > v]
    return out


@dataclass
class CycleVerdict:
    """What :func:`cycle_filter` decided.

    Attributes:
        kept: the edges left, each with the number of triangles through it that close among the kept edges.
        removed: edge -> the reason it was removed.
        triangles: how many triangles were tested; open: how many did not close.
    """

    kept: dict[Edge, int]
    removed: dict[Edge, str]
    triangles: int
    open: int


def cycle_filter(poses: Mapping[Edge, np.ndarray], shapes: Mapping[int, Shape], threshold: float,
                 support: Mapping[Edge, int]) -> CycleVerdict:
    """Remove edges until every triangle of the kept edges closes within ``threshold``.

    Each triangle that does not close holds at least one wrong edge. Greedily, the edge in the most
    open triangles (net of the closed ones it is in; ties: the lower support) is removed, until no
    open triangle is left. A wrong edge is in an open triangle with every pair of right edges around
    it, a right edge only in those that include a wrong one, so wrong edges go first.

    Args:
        poses: (a, b) -> (4, 4) pose mapping scan a into scan b, one entry per edge.
        shapes: scan -> :class:`Shape`.
        threshold: largest loop error (RMS motion, in the scans' units) of a closed triangle.
        support: edge -> its support (the tie-break).
    """
    tris = triangles(poses)
    key = lambda a, b: (a, b) if (a, b) in poses else (b, a)  # noqa: E731
    members: dict[Edge, list[int]] = defaultdict(list)
    closed = np.zeros(len(tris), dtype=bool)
    for t, (a, b, c) in enumerate(tris):
        closed[t] = triangle_error(poses, shapes, a, b, c) <= threshold
        for e in (key(a, b), key(b, c), key(a, c)):
            members[e].append(t)
    alive = np.ones(len(tris), dtype=bool)
    good = {e: int(closed[members[e]].sum()) for e in poses}
    bad = {e: len(members[e]) - good[e] for e in poses}
    removed: dict[Edge, str] = {}
    while True:
        suspects = [e for e in poses if e not in removed and bad[e] > 0]
        if not suspects:
            break
        worst = max(suspects, key=lambda e: (bad[e] - good[e], -support.get(e, 0), e))
        removed[worst] = f"in {bad[worst]} triangle(s) that do not close and {good[worst]} that do"
        for t in members[worst]:
            if not alive[t]:
                continue
            alive[t] = False
            a, b, c = tris[t]
            for e in (key(a, b), key(b, c), key(a, c)):
                if closed[t]:
                    good[e] -= 1
                else:
                    bad[e] -= 1
    kept = {e: good[e] for e in poses if e not in removed}
    return CycleVerdict(kept, removed, len(tris), int((~closed).sum()))


def weak_joint(nodes, edges: Mapping[Edge, int], bridge_support: int, clear=frozenset()) -> tuple[set[int], set[int]] | None:
    """The weakest way a connected graph of scans holds two groups together, if it is too weak: the groups, else None.

    The minimum cut by support (Stoer-Wagner) between two groups of two scans or more (a single
    scan hanging by its edges is not a group: it is merged into its best-supported neighbour and the
    cut sought again). When that cut carries fewer than ``bridge_support`` matches in all, its edges
    must come from at least two scans on each side (independent registrations) or one of them must
    be a clear winner (in ``clear``: its runner-up pose far behind), or the groups are returned to be
    kept apart: a group hung on one scan's ambiguous registrations is where a symmetric room or a
    repeated shelf puts a confident wrong pose, all the group's other poses following it.

    Args:
        nodes: the scans of one connected component. edges: (a, b) -> support, within them.
        bridge_support: the matches a cut needs in all to pass without the other conditions.
        clear: the edges whose pose is a clear winner.
    """
    import networkx as nx

    groups = {n: {n} for n in nodes}  # super-node -> the scans merged into it
    weights: dict[tuple[int, int], float] = defaultdict(float)
    for (a, b), w in edges.items():
        weights[min(a, b), max(a, b)] += w
    while len(groups) >= 4:
        g = nx.Graph()
        g.add_nodes_from(groups)
        g.add_weighted_edges_from((a, b, w) for (a, b), w in weights.items())
        weight, (left, right) = nx.stoer_wagner(g)
        left_scans = set().union(*(groups[n] for n in left))
        right_scans = set().union(*(groups[n] for n in right))
        if weight >= bridge_support:
            return None
        lone = next((side[0] for side, scans in ((left, left_scans), (right, right_scans)) if len(scans) < 2), None)
        if lone is None:
            cut = [(a, b) for a, b in edges if (a in left_scans) != (b in left_scans)]
            ends_left = {a if a in left_scans else b for a, b in cut}
            ends_right = {b if b in right_scans else a for a, b in cut}
            independent = len(ends_left) >= 2 and len(ends_right) >= 2
            return None if independent or any(e in clear for e in cut) else (left_scans, right_scans)
        # merge the lone scan into its best-supported neighbour
        into = max((b if a == lone else a for a, b in weights if lone in (a, b)),
                   key=lambda o: weights[min(lone, o), max(lone, o)])
        groups[into] |= groups.pop(lone)
        merged: dict[tuple[int, int], float] = defaultdict(float)
        for (a, b), w in weights.items():
            a, b = (into if a == lone else a), (into if b == lone else b)
            if a != b:
                merged[min(a, b), max(a, b)] += w
        weights = merged
    return None
