"""Fragments of a room: short stretches of a trajectory, rendered, noised and fused, with exact poses."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from .camera import Intrinsics, room_trajectory
from .fusion import FRAGMENT_VOXEL, fuse_frames, voxelise
from .layout import Room
from .noise import DepthNoise
from .render import DepthRenderer


@dataclass
class Fragment:
    """One fused fragment.

    Attributes:
        points: (N, 3) float64 points (m) in the fragment frame (the first frame's camera).
        normals: (N, 3) float64 unit normals estimated on ``points`` (signs arbitrary).
        pose: (4, 4) float64 fragment-to-world transform.
    """

    points: np.ndarray
    normals: np.ndarray
    pose: np.ndarray


def relative_pose(ref: Fragment, src: Fragment) -> np.ndarray:
    """(4, 4) transform mapping ``src``'s points into ``ref``'s frame (3DMatch's gt.log convention)."""
    return np.linalg.inv(ref.pose) @ src.pose


def tracking_drift(rng: np.random.Generator, frames: int, step_m: float, step_deg: float) -> np.ndarray:
    """(frames, 4, 4) pose errors of a camera tracker: a random walk of small rigid motions.

    The first error is the identity (the fragment frame is the first camera, exactly); each later
    one adds a step whose translation and rotation vector have ``step_m`` metres and ``step_deg``
    degrees of standard deviation per axis. A frame fused with error ``D`` lands where
    ``D @ camera_to_world`` puts it instead of where the true pose does.
    """
    out = np.tile(np.eye(4), (frames, 1, 1))
    for k in range(1, frames):
        step = np.eye(4)
        step[:3, :3] = Rotation.from_rotvec(rng.standard_normal(3) * np.radians(step_deg)).as_matrix()
        step[:3, 3] = rng.standard_normal(3) * step_m
        out[k] = step @ out[k - 1]
    return out


def room_fragments(room: Room, rng: np.random.Generator, *, num_fragments: int = 8, frames: int = 6,
                   span: tuple[float, float] = (0.25, 0.55), intrinsics: Intrinsics | None = None,
                   noise: DepthNoise | None = None, voxel: float = FRAGMENT_VOXEL,
                   min_points: int = 500, drift: tuple[float, float] = (0.0, 0.0)) -> list[Fragment]:
    """Fragments along one loop of a hand-held trajectory around ``room``.

    Each fragment starts at a random phase of the loop and fuses ``frames`` frames spread over a
    phase span drawn in ``span`` (radians of the loop). ``noise=None`` renders ideal depth.
    ``drift`` (metres, degrees per frame; see :func:`tracking_drift`) fuses the frames at the poses
    a drifting tracker would report, while the fragment keeps its exact pose, as real fragments
    fused from tracked frames and posed by a later global alignment do; (0, 0) fuses at the true
    poses and draws nothing from ``rng``. With ``noise.bias_sd > 0`` each frame's depth carries a
    smooth relative error of that standard deviation, half of its variance a field fixed for the
    room's sensor (a calibration error, which moves with the camera) and half drawn per frame.
    Fragments with fewer than ``min_points`` points after voxelisation are dropped.
    """
    intrinsics = intrinsics or Intrinsics()
    renderer = DepthRenderer(room.mesh)
    starts = np.sort(rng.uniform(0, 2 * np.pi, num_fragments))
    spans = rng.uniform(*span, num_fragments)
    phases = (starts[:, None] + spans[:, None] * np.linspace(0, 1, frames)[None]).reshape(-1)
    extrinsics = room_trajectory(rng, room.size, phases).reshape(num_fragments, frames, 4, 4)
    shape = (intrinsics.height, intrinsics.width)
    biased = noise is not None and noise.bias_sd > 0
    sensor_bias = noise.bias_field(shape, rng) if biased else None
    out = []
    for E in extrinsics:
        depths = []
        for e in E:
            depth, incidence = renderer.render(intrinsics, e)
            if noise is None:
                depths.append(depth)
                continue
            bias = None
            if biased:
                bias = noise.bias_sd * (sensor_bias + noise.bias_field(shape, rng)) / np.sqrt(2.0)
            depths.append(noise.apply(depth, incidence, rng, bias=bias))
        max_depth = noise.max_depth if noise is not None else 4.0
        fused_at = E
        if drift[0] > 0 or drift[1] > 0:
            # world-to-camera of a camera whose camera-to-world is D @ inv(E)
            fused_at = E @ np.linalg.inv(tracking_drift(rng, frames, *drift))
        dense = fuse_frames(depths, fused_at, intrinsics, max_depth=max_depth)
        if len(dense) < min_points:
            continue
        points, normals = voxelise(dense, rng, voxel)
        if len(points) >= min_points:
            out.append(Fragment(points=points, normals=normals, pose=np.linalg.inv(E[0])))
    return out
