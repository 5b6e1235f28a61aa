"""Ground: a height field with a gentle slope, smooth bumps and fine roughness, as a triangle mesh."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from scipy.ndimage import gaussian_filter


@dataclass
class Terrain:
    """A height field z = h(x, y) on a square grid centred on the origin.

    Attributes:
        heights: (n, n) float64 heights (m) at the grid nodes; row i is y = -half + i * step, column j is x.
        step: grid spacing (m). half: the grid spans [-half, half] in x and y (m).
    """

    heights: np.ndarray
    step: float
    half: float

    def height_at(self, xy: np.ndarray) -> np.ndarray:
        """Heights (m) of the surface at points ``xy`` (..., 2), bilinear between nodes (clamped at the border)."""
        xy = np.asarray(xy, dtype=np.float64)
        n = self.heights.shape[0]
        g = np.clip((xy + self.half) / self.step, 0, n - 1 - 1e-9)
        j, i = np.floor(g[..., 0]).astype(int), np.floor(g[..., 1]).astype(int)
        fx, fy = g[..., 0] - j, g[..., 1] - i
        h = self.heights
        return ((1 - fy) * ((1 - fx) * h[i, j] + fx * h[i, j + 1]) + fy * ((1 - fx) * h[i + 1, j] + fx * h[i + 1, j + 1]))

    def mesh(self) -> trimesh.Trimesh:
        """The surface as an open triangle mesh (two triangles a grid cell)."""
        n = self.heights.shape[0]
        axis = -self.half + self.step * np.arange(n)
        x, y = np.meshgrid(axis, axis)
        vertices = np.stack([x, y, self.heights], axis=-1).reshape(-1, 3)
        idx = np.arange(n * n).reshape(n, n)
        a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]
        faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
        return trimesh.Trimesh(vertices, faces, process=False)


def make_terrain(rng: np.random.Generator, half: float, *, step: float = 0.25, slope_deg: float = 3.0, bumps: float = 0.3,
                 bump_scale: float = 6.0, roughness: float = 0.02) -> Terrain:
    """A random ground patch of ``2 half`` metres a side.

    Args:
        rng: the only source of randomness.
        half: half the side (m). step: grid spacing (m).
        slope_deg: the mean slope, in a random direction, is drawn up to this (degrees).
        bumps: standard deviation (m) of smooth hills and hollows of about ``bump_scale`` metres.
        roughness: standard deviation (m) of node-to-node roughness (tufts, clods, roots).
    """
    n = int(np.ceil(2 * half / step)) + 1
    axis = -half + step * np.arange(n)
    x, y = np.meshgrid(axis, axis)
    direction = rng.uniform(0, 2 * np.pi)
    slope = np.tan(np.radians(rng.uniform(0, slope_deg)))
    z = slope * (np.cos(direction) * x + np.sin(direction) * y)
    smooth = gaussian_filter(rng.standard_normal((n, n)), sigma=bump_scale / step, mode="reflect")
    z += bumps * smooth / max(smooth.std(), 1e-12)
    rough = gaussian_filter(rng.standard_normal((n, n)), sigma=0.6)
    z += roughness * rough / max(rough.std(), 1e-12)
    return Terrain(heights=z - z[n // 2, n // 2], step=step, half=half)
