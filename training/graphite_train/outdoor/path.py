"""Scan positions: a random smooth walk through a scene, the sensor on a mount above the ground."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from .layout import OutdoorScene


def _clear(scene: OutdoorScene, xy: np.ndarray, clearance: float) -> bool:
    """True when ``xy`` lies inside the walking area and ``clearance`` metres from every obstacle."""
    if np.linalg.norm(xy) > scene.walk_radius:
        return False
    if not len(scene.obstacles):
        return True
    return bool((np.linalg.norm(scene.obstacles[:, :2] - xy, axis=1) - scene.obstacles[:, 2]).min() > clearance)


def walk(scene: OutdoorScene, rng: np.random.Generator, count: int, *, step: tuple[float, float] = (0.8, 2.5),
         turn_deg: float = 30.0, clearance: float = 0.3, tries: int = 40) -> np.ndarray:
    """(count, 2) positions (m) of a random walk: steps of ``step`` metres, the heading turning by a
    gaussian of ``turn_deg`` a step, every position clear of obstacles and inside the walking area.

    A blocked step is tried again with wider turns; after ``tries`` blocked tries (boxed in) the walk
    goes on from a random earlier position, in a random direction, so it branches but never stands
    still. The walk starts at a random clear spot.
    """
    for _ in range(200):
        start = rng.uniform(-1, 1, 2) * scene.walk_radius
        if _clear(scene, start, clearance):
            break
    else:
        raise RuntimeError(f"no clear spot to start a walk in this {scene.kind} scene")
    out, base, heading = [start], start, rng.uniform(0, 2 * np.pi)
    for _ in range(50 * count):
        if len(out) == count:
            return np.array(out)
        for k in range(tries):
            h = heading + rng.normal(0.0, np.radians(turn_deg) * (1 + k / 4))
            xy = base + rng.uniform(*step) * np.array([np.cos(h), np.sin(h)])
            if _clear(scene, xy, clearance):
                out.append(xy)
                base, heading = xy, h
                break
        else:
            base, heading = out[int(rng.integers(len(out)))], rng.uniform(0, 2 * np.pi)
    raise RuntimeError(f"the walk is boxed in in this {scene.kind} scene")


def scan_poses(scene: OutdoorScene, rng: np.random.Generator, count: int, *, height: tuple[float, float] = (0.3, 1.8),
               step: tuple[float, float] = (0.8, 2.5), yaw_step_deg: float = 40.0, level_deg: float = 1.5) -> np.ndarray:
    """(count, 4, 4) sensor-to-scene poses of scans along a :func:`walk`.

    The mount's height above the ground is drawn once per walk in ``height`` (m) and varies by a few
    centimetres from scan to scan; the yaw starts at random and turns by a gaussian of
    ``yaw_step_deg`` a scan, independently of the walking direction (the scanner is set down facing
    anywhere); roll and pitch are gaussian of ``level_deg`` (a mount levelled by eye).
    """
    xy = walk(scene, rng, count, step=step)
    base = rng.uniform(*height)
    z = scene.terrain.height_at(xy) + base + rng.normal(0.0, 0.03, count)
    yaw = rng.uniform(0, 2 * np.pi) + np.cumsum(rng.normal(0.0, np.radians(yaw_step_deg), count))
    tilt = rng.normal(0.0, np.radians(level_deg), (count, 2))
    poses = np.tile(np.eye(4), (count, 1, 1))
    poses[:, :3, :3] = Rotation.from_euler("zyx", np.c_[yaw, tilt]).as_matrix()
    poses[:, :3, 3] = np.c_[xy, z]
    return poses
