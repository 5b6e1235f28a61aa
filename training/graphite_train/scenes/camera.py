"""Pinhole depth cameras and smooth hand-held trajectories through a room."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Intrinsics:
    """A pinhole camera (pixels). ``hfov_deg`` sets the focal length: fx = fy = width / (2 tan(hfov / 2))."""

    width: int = 160
    height: int = 120
    hfov_deg: float = 58.0

    @property
    def matrix(self) -> np.ndarray:
        """(3, 3) float64 K with the principal point at the image centre."""
        f = self.width / (2.0 * np.tan(np.radians(self.hfov_deg) / 2.0))
        return np.array([[f, 0.0, self.width / 2.0], [0.0, f, self.height / 2.0], [0.0, 0.0, 1.0]])


def look_at(eye: np.ndarray, target: np.ndarray, roll: float = 0.0) -> np.ndarray:
    """World-to-camera (4, 4) extrinsic of a camera at ``eye`` looking at ``target`` (world z up).

    Camera axes follow the computer-vision convention: x right, y down, z forward.
    """
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, np.array([0.0, 0.0, 1.0]))
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = np.cos(roll), np.sin(roll)
    x, y = c * x + s * y, -s * x + c * y
    R = np.stack([x, y, z])  # rows: camera axes in world coordinates
    E = np.eye(4)
    E[:3, :3] = R
    E[:3, 3] = -R @ eye
    return E


def _smooth(rng: np.random.Generator, t: np.ndarray, amplitude: float, harmonics: int = 3) -> np.ndarray:
    """A random smooth periodic signal sum_k a_k sin(k t + phi_k) with |signal| <= amplitude."""
    a = rng.uniform(-1, 1, harmonics) / np.arange(1, harmonics + 1)
    a *= amplitude / max(np.abs(a).sum(), 1e-12)
    phi = rng.uniform(0, 2 * np.pi, harmonics)
    return (a[:, None] * np.sin(np.arange(1, harmonics + 1)[:, None] * t[None] + phi[:, None])).sum(axis=0)


def room_trajectory(rng: np.random.Generator, room_size: np.ndarray, t: np.ndarray, margin: float = 0.7) -> np.ndarray:
    """Extrinsics (T, 4, 4) along one loop around a room, sampled at phases ``t`` (radians, any range).

    The camera walks an ellipse inside the room (``margin`` metres from the walls, radius and
    height wobbling smoothly), looks outwards at the walls and furniture with a smoothly varying
    yaw offset and a downward pitch of 20-50 degrees, and rolls by a few degrees, as a hand-held
    scan does.
    """
    W, D, H = room_size
    ax, ay = max(W / 2 - margin, 0.2), max(D / 2 - margin, 0.2)
    radius = 0.6 + 0.3 * np.tanh(_smooth(rng, t, 1.5))
    height = rng.uniform(1.2, 1.7) + _smooth(rng, t, 0.2)
    yaw_offset = _smooth(rng, t, np.radians(50))
    pitch = np.radians(35) + _smooth(rng, t, np.radians(15))
    roll = _smooth(rng, t, np.radians(6))
    direction = rng.choice([-1.0, 1.0])
    out = []
    for k, tk in enumerate(t):
        ph = direction * tk
        eye = np.array([ax * radius[k] * np.cos(ph), ay * radius[k] * np.sin(ph), height[k]])
        yaw = ph + yaw_offset[k]
        d = np.array([np.cos(yaw) * np.cos(pitch[k]), np.sin(yaw) * np.cos(pitch[k]), -np.sin(pitch[k])])
        out.append(look_at(eye, eye + d, roll[k]))
    return np.stack(out)
