"""Self-augmentation: two synthetic views of one real scan, and their matched patches.

A view is what another fragment of the same place might have measured: the scan in a random
rigid frame, re-voxelised on that frame's grid (another sampling of the same surface), cut to a
partial view by a random plane, thinned by point dropout, with depth noise, seen from a sensor
moved a little (points that would face away from it are dropped), normals estimated afresh. The
positives are the same surface point in both views, known exactly because both views come from
one scan. Lengths are in voxels of the scan unless named otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from ..errors import InvalidArgumentError
from ..io.conversion import estimate_normals, orient_normals
from ..network import GraphConfig
from .pairs import Cloud, PairSet, patch_pairs

#: A view keeps at most this share of points when its crop would leave fewer than this many.
MIN_VIEW_POINTS = 200


@dataclass(frozen=True)
class ViewConfig:
    """How far a view departs from its scan.

    Attributes:
        keep: the share of the scan a view keeps after its crop, drawn uniformly in this range.
        dropout: the share of points dropped at random, drawn uniformly in this range.
        noise: standard deviation of the Gaussian noise added to every point, voxels, drawn in this range.
        sensor_shift: the sensor moves by up to this share of the scan's median range (0: it stays).
        match_distance: a point of one view is the positive of a point of the other when their
            noise-free positions lie this close, voxels.
    """

    keep: tuple[float, float] = (0.5, 0.9)
    dropout: tuple[float, float] = (0.0, 0.2)
    noise: tuple[float, float] = (0.0, 0.3)
    sensor_shift: float = 0.15
    match_distance: float = 0.5

    def __post_init__(self) -> None:
        for name, (lo, hi), top in (("keep", self.keep, 1.0), ("dropout", self.dropout, 0.9), ("noise", self.noise, 5.0)):
            if not 0 <= lo <= hi <= top:
                raise InvalidArgumentError(f"ViewConfig.{name} must be a range 0 <= min <= max <= {top:g}, got {(lo, hi)}")
        if self.keep[0] <= 0:
            raise InvalidArgumentError(f"ViewConfig.keep must keep some points, got {self.keep}")
        if not 0 <= self.sensor_shift <= 1 or not self.match_distance > 0:
            raise InvalidArgumentError("ViewConfig.sensor_shift must lie in [0, 1] and match_distance be > 0")


@dataclass(frozen=True)
class View:
    """One view of a scan.

    Attributes:
        cloud: the view in its own frame (noisy points, estimated unit normals, its sensor or None).
        clean: (M, 3) float64 the view's noise-free points mapped back into the scan's coordinates.
    """

    cloud: Cloud
    clean: np.ndarray


def make_view(scan: Cloud, voxel: float, rng: np.random.Generator, config: ViewConfig = ViewConfig()) -> View:
    """A random view of ``scan`` (a prepared cloud: points (N, 3), unit normals, sensor or None).

    The steps, in order: the sensor moves (when there is one) and the points that face away from
    its new position are dropped; a random plane crops the rest to ``config.keep`` of it; random
    dropout; a random rotation and grid offset, then a voxel grid of ``voxel``; noise; normals
    estimated within 2 voxels (30 neighbours), as ``prepare_cloud`` does.

    Returns:
        The view; a view keeps at least :data:`MIN_VIEW_POINTS` points when the scan has them.
    """
    points = scan.points
    keep = np.ones(len(points), dtype=bool)
    sensor = None if scan.sensor is None else np.asarray(scan.sensor, dtype=np.float64)
    if sensor is not None and config.sensor_shift > 0:
        reach = float(np.median(np.linalg.norm(points - sensor, axis=1)))
        shifted = sensor + _unit(rng) * rng.uniform(0, config.sensor_shift) * reach
        facing = orient_normals(points, scan.normals, sensor)  # the normals the first sensor saw
        keep &= np.einsum("ij,ij->i", facing, shifted - points) > 0
        sensor = shifted
    direction = _unit(rng)
    height = points @ direction
    cut = np.quantile(height[keep], rng.uniform(*config.keep)) if keep.any() else np.inf
    keep &= height <= cut
    keep &= rng.random(len(points)) >= rng.uniform(*config.dropout)
    if keep.sum() < MIN_VIEW_POINTS:
        keep = np.ones(len(points), dtype=bool)
    R = Rotation.random(random_state=rng).as_matrix()
    t = rng.uniform(0, voxel, 3)
    moved = points[keep] @ R.T + t
    grid = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(moved)).voxel_down_sample(voxel)
    clean_view = np.asarray(grid.points).copy()
    noisy = clean_view + rng.normal(0.0, rng.uniform(*config.noise) * voxel, clean_view.shape)
    normals = estimate_normals(noisy, radius=2.0 * voxel, max_nn=30)
    view_sensor = None if sensor is None else R @ sensor + t
    return View(Cloud(noisy, normals, view_sensor), (clean_view - t) @ R)


def view_pairs(scan: Cloud, voxel: float, rng: np.random.Generator, *, count: int, radius: float, patch_size: int,
               graph: GraphConfig, group: int, to_group: np.ndarray | None = None,
               config: ViewConfig = ViewConfig()) -> PairSet:
    """Up to ``count`` matched patch pairs between two random views of ``scan``.

    Args:
        scan: the prepared scan; voxel: its voxel (cloud units).
        rng: draws both views and the seeds.
        count: pairs wanted; radius: their patch radius; patch_size, graph: the model's patch rules.
        group: the pairs' group; to_group: (4, 4) from the scan's coordinates into the group's
            frame (None: the group is the scan itself).
        config: the views' randomness.

    Returns:
        The pairs: anchors from the first view at random points that the second view also holds
        (noise-free positions within ``config.match_distance`` voxels), positives at those points.
    """
    first, second = make_view(scan, voxel, rng, config), make_view(scan, voxel, rng, config)
    dist, nearest = cKDTree(second.clean).query(first.clean, distance_upper_bound=config.match_distance * voxel)
    shared = np.flatnonzero(np.isfinite(dist))
    if len(shared) == 0:
        return PairSet.empty(patch_size)
    seeds = np.sort(rng.choice(shared, size=min(count, len(shared)), replace=False))
    world = first.clean[seeds]
    if to_group is not None:
        world = world @ to_group[:3, :3].T + to_group[:3, 3]
    return patch_pairs(first.cloud, seeds, second.cloud, nearest[seeds], radius=radius, patch_size=patch_size, graph=graph,
                       group=group, world=world)


def _unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)
