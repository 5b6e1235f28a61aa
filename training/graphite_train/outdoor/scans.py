"""Laser scans of a scene: rays cast from a sensor pose, returns kept and noised, points in the sensor's frame, voxelised."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from graphite_features.io.conversion import estimate_normals

from ..scenes.fragments import Fragment
from ..scenes.fusion import voxelise
from .cast import LaserRenderer
from .layout import OutdoorScene
from .returns import LaserReturns
from .scanner import Scanner

#: The ETH benchmark's voxel (m).
OUTDOOR_VOXEL = 0.05
#: Voxel rules of :func:`take_scan`.
VOXEL_RULES = ("centroid", "member")


@dataclass
class RawScan:
    """The returns of one scan before voxelisation.

    Attributes:
        points: (N, 3) float64 points (m) in the sensor's frame (sensor at the origin).
        line: (N,) float64 tilt of the scan plane (tilting scanner) or elevation of the beam (spinning lidar) of each return, radians.
        exact_range: (N,) float64 noise-free range of each return (m).
    """

    points: np.ndarray
    line: np.ndarray
    exact_range: np.ndarray


def laser_returns(renderer: LaserRenderer, scene: OutdoorScene, sensor_pose: np.ndarray, scanner: Scanner,
                  returns: LaserReturns, rng: np.random.Generator) -> RawScan:
    """The returns of one scan from ``sensor_pose`` ((4, 4) sensor-to-scene) by ``scanner``, under the return model."""
    directions, line = scanner.directions(rng)
    R, t = sensor_pose[:3, :3], sensor_pose[:3, 3]
    r, cos, face = renderer.cast(t, directions @ R.T)
    hit = face >= 0
    keep = np.zeros(len(r), dtype=bool)
    keep[hit] = returns.detected(r[hit], cos[hit], scene.reflectivity[face[hit]], rng)
    measured = returns.noisy(r[keep], rng)
    return RawScan(points=directions[keep] * measured[:, None], line=line[keep], exact_range=r[keep])


def voxel_centroids(points: np.ndarray, voxel: float) -> np.ndarray:
    """(M, 3) float64 mean of the points (N, 3) in each occupied voxel of a grid anchored at the origin, in the
    voxels' lexicographic order (Open3D's ``voxel_down_sample``, the SDK's downsampling, but in a fixed order)."""
    _, inverse, counts = np.unique(np.floor(points / voxel).astype(np.int64), axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    sums = np.stack([np.bincount(inverse, weights=points[:, k], minlength=len(counts)) for k in range(3)], axis=1)
    return sums / counts[:, None]


def take_scan(renderer: LaserRenderer, scene: OutdoorScene, sensor_pose: np.ndarray, scanner: Scanner,
              returns: LaserReturns, rng: np.random.Generator, voxel: float = OUTDOOR_VOXEL, rule: str = "centroid") -> Fragment:
    """One scan as a fragment: its returns voxelised on a grid anchored at the sensor, with normals estimated as the
    extractor does, in the sensor's frame, and its exact pose (``sensor_pose``).

    ``rule``: ``"centroid"`` keeps the mean of each voxel's returns (as the SDK downsamples); ``"member"``
    keeps one of them at random (as the 3DMatch fragments were made).
    """
    raw = laser_returns(renderer, scene, sensor_pose, scanner, returns, rng)
    if rule == "centroid":
        points = voxel_centroids(raw.points, voxel)
        normals = estimate_normals(points, max_nn=30)
    elif rule == "member":
        points, normals = voxelise(raw.points, rng, voxel)
    else:
        raise ValueError(f"unknown voxel rule {rule!r}; rules: {', '.join(VOXEL_RULES)}")
    return Fragment(points=points, normals=normals, pose=np.asarray(sensor_pose, dtype=np.float64))
