"""Pseudo-poses: register the user's scans with the current model and keep only the registrations that confirm each other.

A pass (:func:`registration_pass`): every scan is described at farthest-point seeds; every pair of
scans is scored by its count of mutual descriptor matches (a cheap stand-in for overlap) and each
scan keeps its best-scored partners as candidates; each candidate is registered from its mutual
matches by the spatial-consistency filter (:func:`~graphite_features.consistency.consistent_correspondences`)
and refined by point-to-plane ICP; a registration is *confirmed* when it closes a triangle: for
some third scan k, the pose i <- k <- j lands scan j's points within a few voxels of the pose
i <- j. Two wrong registrations rarely compose into a third (SGP, Yang et al. 2021, keeps
registrations the same way before training on them).

Poses follow the 3DMatch ``gt.log`` convention: the pose of pair (i, j) maps scan j into scan i's frame.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from scipy.spatial import cKDTree

from ..consistency import consistent_correspondences
from ..errors import InvalidArgumentError, check_positive, check_positive_int
from ..extractor import GraphiteExtractor
from ..io.conversion import PointSet, to_legacy_point_cloud
from ..network import GraphConfig
from ..patches import select_seeds
from ..pipeline import refine_icp
from .pairs import Cloud, PairSet, patch_pairs

#: ICP moves this many random points of the source scan (seeded by its index): the pose of a
#: 20k-point scan is as well determined by them, at a sixth of the time.
ICP_POINTS = 3000
#: ``progress(done, total)``.
Progress = Callable[[int, int], None]


@dataclass(frozen=True)
class PoseConfig:
    """How scans are registered and confirmed; distances in voxels.

    Attributes:
        seeds_per_scan: farthest-point patches described per scan (one radius, the model's).
        candidates_per_scan: partners each scan tries to register with, those with the most
            mutual descriptor matches, counted among the first ``count_seeds`` seeds of each
            (farthest-point order: they spread over the scan; None: all of them, which finds a
            quarter more confirmed pairs on a 60-scan scene than 500).
        min_inliers: consistent matches a registration needs to count at all.
        consistency_voxels: the consistency filter's distance (4: 0.1 m at 2.5 cm, the 3DMatch inlier distance).
        icp_voxels: ICP's correspondence distance, and the distance within which a point overlaps the other scan.
        cycle_voxels: a triangle closes when the composed pose moves scan j's points (root mean square)
            less than this from the direct pose.
    """

    seeds_per_scan: int = 1500
    candidates_per_scan: int = 8
    count_seeds: int | None = None
    min_inliers: int = 15
    consistency_voxels: float = 4.0
    icp_voxels: float = 1.5
    cycle_voxels: float = 4.0

    def __post_init__(self) -> None:
        for name in ("seeds_per_scan", "candidates_per_scan", "count_seeds", "min_inliers"):
            if getattr(self, name) is not None:
                check_positive_int(f"PoseConfig.{name}", getattr(self, name), minimum=3 if name == "min_inliers" else 1)
        for name in ("consistency_voxels", "icp_voxels", "cycle_voxels"):
            check_positive(f"PoseConfig.{name}", getattr(self, name))


@dataclass(frozen=True)
class PairPose:
    """One registration: ``transformation`` (4, 4) maps scan j into scan i's frame (i < j).

    ``inliers`` of ``matches`` mutual matches agree with it (the consistency filter's count);
    ``overlap`` is ICP's fitness, the share of scan j's points (of :data:`ICP_POINTS` random ones)
    within ``icp_voxels`` of scan i.
    """

    i: int
    j: int
    transformation: np.ndarray
    inliers: int
    matches: int
    overlap: float


@dataclass
class PoseGraph:
    """The registrations of one pass over ``count`` scans and which of them are confirmed.

    Attributes:
        count: scans.
        poses: (i, j) with i < j -> :class:`PairPose`, every registration with enough inliers.
        confirmed: the pairs of ``poses`` that close a consistent triangle.
    """

    count: int
    poses: dict[tuple[int, int], PairPose] = field(default_factory=dict)
    confirmed: set[tuple[int, int]] = field(default_factory=set)

    def pose(self, i: int, j: int) -> np.ndarray:
        """(4, 4) mapping scan j into scan i's frame, for a registered pair in either order."""
        if (i, j) in self.poses:
            return self.poses[i, j].transformation
        return np.linalg.inv(self.poses[j, i].transformation)

    def restricted(self, scans: Sequence[int]) -> PoseGraph:
        """The registrations between ``scans`` only (the confirmations kept as they are)."""
        keep = set(int(s) for s in scans)
        poses = {k: v for k, v in self.poses.items() if k[0] in keep and k[1] in keep}
        return PoseGraph(self.count, poses, {k for k in self.confirmed if k in poses})

    def frames(self) -> tuple[np.ndarray, np.ndarray]:
        """Each scan's group and its pose in the group's frame, over the confirmed registrations.

        A group is a connected set of confirmed pairs; its frame is that of its best-connected scan,
        reached along a breadth-first tree. A scan in no confirmed pair is a group of its own.

        Returns:
            group (count,) int64 (the index of the group's root scan) and to_group (count, 4, 4).
        """
        neighbours: dict[int, list[int]] = {s: [] for s in range(self.count)}
        for i, j in sorted(self.confirmed):
            neighbours[i].append(j)
            neighbours[j].append(i)
        group = np.full(self.count, -1, dtype=np.int64)
        to_group = np.tile(np.eye(4), (self.count, 1, 1))
        order = sorted(range(self.count), key=lambda s: (-len(neighbours[s]), s))
        for root in order:
            if group[root] >= 0:
                continue
            group[root], queue = root, [root]
            while queue:
                a = queue.pop(0)
                for b in neighbours[a]:
                    if group[b] < 0:
                        group[b] = root
                        to_group[b] = to_group[a] @ self.pose(a, b)
                        queue.append(b)
        return group, to_group

    def to_state(self) -> dict:
        """Plain Python values (for a checkpoint)."""
        return {"count": self.count, "confirmed": sorted([list(k) for k in self.confirmed]),
                "poses": [[p.i, p.j, p.transformation.tolist(), p.inliers, p.matches, p.overlap] for p in self.poses.values()]}

    @classmethod
    def from_state(cls, state: dict) -> PoseGraph:
        """Inverse of :meth:`to_state`."""
        poses = {(int(i), int(j)): PairPose(int(i), int(j), np.array(T, dtype=np.float64), int(n), int(m), float(o))
                 for i, j, T, n, m, o in state["poses"]}
        return cls(int(state["count"]), poses, {(int(i), int(j)) for i, j in state["confirmed"]})


@dataclass(frozen=True)
class Described:
    """The descriptors of one pass: per scan, descriptors (S, D) float32 and the point index (S,) each stands for."""

    descriptors: list[np.ndarray]
    indices: list[np.ndarray]


def describe_scans(extractor: GraphiteExtractor, clouds: Sequence[Cloud], scans: Sequence[int], count: int, seed: int,
                   progress: Progress | None = None) -> Described:
    """Describe ``count`` farthest-point seeds (seeded by ``seed`` and the scan's index) of each scan in ``scans``.

    Scans not in ``scans`` get empty arrays. ``extractor`` describes with its own radius and each
    cloud's own sensor.
    """
    dim = extractor.model.config.descriptor_dim * len(extractor.options.radius_scales)
    descriptors = [np.zeros((0, dim), dtype=np.float32) for _ in clouds]
    indices = [np.zeros(0, dtype=np.int64) for _ in clouds]
    for done, s in enumerate(scans):
        c = clouds[s]
        seeds = select_seeds(c.points, None, default_count=count, method="fps", rng_seed=seed + int(s))
        out = extractor.describe(PointSet(c.points, c.normals, c.sensor), seeds, keypoints=False,
                                 viewpoint=c.sensor)
        descriptors[s], indices[s] = out.descriptors, seeds
        if progress is not None:
            progress(done + 1, len(scans))
    return Described(descriptors, indices)


def _nearest_both(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest neighbours of unit descriptors (S, D) and (T, D) both ways: the index into b of each a row
    (S,) and the index into a of each b row (T,). The products run in torch; numpy's row argmax is
    ten times faster than torch's on the CPU."""
    with torch.inference_mode():
        sim = (torch.from_numpy(a) @ torch.from_numpy(b).T).numpy()
    return sim.argmax(axis=1), np.ascontiguousarray(sim.T).argmax(axis=1)


def mutual_matches(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(K, 2) int64 rows (index into a, index into b) of mutual nearest neighbours of unit descriptors (S, D), (T, D)."""
    ab, ba = _nearest_both(a, b)
    rows = np.flatnonzero(ba[ab] == np.arange(len(a)))
    return np.stack([rows, ab[rows]], axis=1).astype(np.int64)


def mutual_counts(described: Described, scans: Sequence[int], first: int | None = None) -> np.ndarray:
    """(N, N) int64 mutual-match counts between every two of ``scans`` (0 elsewhere and on the diagonal),
    on the ``first`` descriptors of each scan (None: all)."""
    n = len(described.descriptors)
    counts = np.zeros((n, n), dtype=np.int64)
    ordered = sorted(int(s) for s in scans)
    heads = {s: described.descriptors[s][:first] for s in ordered}
    for x, i in enumerate(ordered):
        for j in ordered[x + 1:]:
            ab, ba = _nearest_both(heads[i], heads[j])
            counts[i, j] = counts[j, i] = int((ba[ab] == np.arange(len(ab))).sum())
    return counts


def candidate_pairs(counts: np.ndarray, scans: Sequence[int], per_scan: int) -> list[tuple[int, int]]:
    """(i, j), i < j, sorted: each scan of ``scans`` with its ``per_scan`` partners of most mutual matches."""
    pairs = set()
    allowed = np.zeros(len(counts), dtype=bool)
    allowed[list(scans)] = True
    for i in scans:
        row = np.where(allowed, counts[i], -1)
        row[i] = -1
        for j in np.argsort(-row, kind="stable")[:per_scan]:
            if row[j] > 0:
                pairs.add((min(i, int(j)), max(i, int(j))))
    return sorted(pairs)


def register_pair(clouds: Sequence[Cloud], legacy: dict, described: Described, i: int, j: int, voxel: float,
                  config: PoseConfig) -> PairPose | None:
    """Register scan j onto scan i from their mutual matches; None when fewer than ``config.min_inliers`` agree."""
    match = mutual_matches(described.descriptors[j], described.descriptors[i])
    if len(match) < config.min_inliers:
        return None
    src = clouds[j].points[described.indices[j][match[:, 0]]]
    tgt = clouds[i].points[described.indices[i][match[:, 1]]]
    found = consistent_correspondences(src, tgt, config.consistency_voxels * voxel)
    inliers = int(found.inliers.sum())
    if inliers < config.min_inliers:
        return None
    for s in (i, j):
        if s not in legacy:
            c = clouds[s]
            probe = np.random.default_rng(s).choice(len(c.points), size=min(ICP_POINTS, len(c.points)), replace=False)
            legacy[s] = (to_legacy_point_cloud(c.points, c.normals), to_legacy_point_cloud(c.points[np.sort(probe)]))
    icp = refine_icp(legacy[j][1], legacy[i][0], found.transformation, config.icp_voxels * voxel)
    return PairPose(i, j, np.asarray(icp.transformation).copy(), inliers, len(match), float(icp.fitness))


def confirm_cycles(graph: PoseGraph, clouds: Sequence[Cloud], voxel: float, config: PoseConfig, *, probe: int = 200,
                   seed: int = 0) -> set[tuple[int, int]]:
    """The registrations of ``graph`` that close a triangle: some k with pose(i, k) pose(k, j) ~ pose(i, j).

    The composed and the direct pose must move ``probe`` random points of scan j apart by less
    than ``config.cycle_voxels`` (root mean square); all three pairs of a closed triangle are confirmed.
    """
    rng = np.random.default_rng(seed)
    probes = {}
    linked: dict[int, set[int]] = {}
    for i, j in graph.poses:
        linked.setdefault(i, set()).add(j)
        linked.setdefault(j, set()).add(i)
    confirmed = set()
    limit = config.cycle_voxels * voxel
    for i, j in sorted(graph.poses):
        for k in sorted(linked[i] & linked[j]):
            if j not in probes:
                pts = clouds[j].points
                probes[j] = pts[rng.choice(len(pts), size=min(probe, len(pts)), replace=False)]
            direct, composed = graph.pose(i, j), graph.pose(i, k) @ graph.pose(k, j)
            p = probes[j]
            gap = (p @ direct[:3, :3].T + direct[:3, 3]) - (p @ composed[:3, :3].T + composed[:3, 3])
            if np.sqrt((gap ** 2).sum(axis=1).mean()) < limit:
                confirmed.update({(i, j), (min(i, k), max(i, k)), (min(j, k), max(j, k))})
    return confirmed


def registration_pass(extractor: GraphiteExtractor, clouds: Sequence[Cloud], scans: Sequence[int], voxel: float,
                      config: PoseConfig, *, seed: int = 0, progress: Callable[[str, int, int], None] | None = None
                      ) -> tuple[PoseGraph, Described]:
    """Describe ``scans``, register their candidate pairs and confirm them (see the module docstring).

    Args:
        extractor: describes (its radius, patch size, threads); each cloud with its own sensor.
        clouds: every scan, prepared; scans: the indices taking part.
        voxel: the scans' voxel (cloud units).
        config: the pass's counts and distances; seed: seeds the seeds.
        progress: optional ``progress(stage, done, total)``: "describing", then "registering".

    Returns:
        The registrations (over all of ``clouds``' indices) and the descriptors.
    """
    if len(scans) < 2:
        raise InvalidArgumentError(f"a registration pass needs at least 2 scans, got {len(scans)}")
    report = progress or (lambda stage, done, total: None)
    described = describe_scans(extractor, clouds, scans, config.seeds_per_scan, seed,
                               progress=lambda d, t: report("describing", d, t))
    pairs = candidate_pairs(mutual_counts(described, scans, config.count_seeds), scans, config.candidates_per_scan)
    graph, legacy = PoseGraph(len(clouds)), {}
    for done, (i, j) in enumerate(pairs):
        found = register_pair(clouds, legacy, described, i, j, voxel, config)
        if found is not None:
            graph.poses[i, j] = found
        report("registering", done + 1, len(pairs))
    graph.confirmed = confirm_cycles(graph, clouds, voxel, config, seed=seed)
    return graph, described


def pose_pairs(clouds: Sequence[Cloud], graph: PoseGraph, scans: Sequence[int], voxel: float, rng: np.random.Generator, *,
               count: int, radii: Sequence[float], patch_size: int, graph_config: GraphConfig,
               config: PoseConfig) -> PairSet:
    """Matched patch pairs across the confirmed registrations between ``scans``.

    For each confirmed pair (i, j), in sorted order: up to ``count`` random points of scan j whose
    image under the pose has a point of scan i within ``config.icp_voxels`` are the anchors, those
    nearest points of scan i the positives; the pair's patch radius is ``radii[k % len(radii)]``
    for the k-th pair. Groups and positions come from :meth:`PoseGraph.frames` of the restricted graph.
    """
    sub = graph.restricted(scans)
    group, to_group = sub.frames()
    sets = []
    for k, (i, j) in enumerate(sorted(sub.confirmed)):
        T = sub.pose(i, j)
        warped = clouds[j].points @ T[:3, :3].T + T[:3, 3]
        dist, nearest = cKDTree(clouds[i].points).query(warped, distance_upper_bound=config.icp_voxels * voxel)
        shared = np.flatnonzero(np.isfinite(dist))
        if len(shared) == 0:
            continue
        seeds = np.sort(rng.choice(shared, size=min(count, len(shared)), replace=False))
        world = warped[seeds] @ to_group[i][:3, :3].T + to_group[i][:3, 3]
        sets.append(patch_pairs(clouds[j], seeds, clouds[i], nearest[seeds], radius=radii[k % len(radii)],
                                patch_size=patch_size, graph=graph_config, group=int(group[i]), world=world))
    return PairSet.concat(sets, patch_size)
