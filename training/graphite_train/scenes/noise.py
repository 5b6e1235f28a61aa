"""A structured-light depth-sensor noise model (Kinect-like), applied to ideal depth images.

In order: gaussian axial noise whose standard deviation grows with depth,
sigma(z) = a + b (z - z0)^2 (Nguyen, Izadi and Lovell, 3DIMPVT 2012: a = 1.2 mm, b = 1.9 mm/m^2,
z0 = 0.4 m); quantisation in disparity space (depth is measured as a disparity in sub-pixel
steps of the sensor's own resolution, so the depth step grows as z^2); and dropped returns
(0 depth) at grazing angles, next to depth edges, beyond the working range and at random.
Optionally, before all of these, a smooth multiplicative bias (a low-frequency error field over
the image, as an imperfectly calibrated structured-light sensor's depth distortion): the
per-pixel noise averages out over fused frames, the bias does not.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import maximum_filter, zoom


@dataclass(frozen=True)
class DepthNoise:
    """Parameters of the noise model (metres, degrees).

    Attributes:
        sigma_a / sigma_b / sigma_z0: axial noise sigma(z) = sigma_a + sigma_b (z - sigma_z0)^2.
        disparity_constant: focal length (sensor pixels) times baseline (m); 580 px x 7.5 cm
            for a Kinect v1. Disparity d = disparity_constant / z.
        subpixel: disparity steps per sensor pixel (1/8 pixel: Kinect v1). 0 disables quantisation.
        grazing_start / grazing_end: incidence angles between which the probability of a
            dropped return rises linearly from 0 to 1.
        edge_jump: a pixel is a depth edge when a 4-neighbour is farther by more than
            ``edge_jump`` times its depth; ``edge_drop`` is the chance of dropping each pixel
            within one pixel of an edge (on both sides).
        random_drop: chance of dropping any valid pixel.
        min_depth / max_depth: working range; returns outside it are dropped.
        bias_sd: standard deviation of the smooth relative depth error (0.003: 3 mm at 1 m);
            0 disables it. bias_cells: the error field is a cubic interpolation of independent
            gaussian values on a grid this many cells high (so it varies over about a
            ``1/bias_cells`` of the image).
    """

    sigma_a: float = 0.0012
    sigma_b: float = 0.0019
    sigma_z0: float = 0.4
    disparity_constant: float = 580.0 * 0.075
    subpixel: int = 8
    grazing_start: float = 70.0
    grazing_end: float = 88.0
    edge_jump: float = 0.04
    edge_drop: float = 0.7
    random_drop: float = 0.01
    min_depth: float = 0.4
    max_depth: float = 4.0
    bias_sd: float = 0.0
    bias_cells: int = 4

    def sigma(self, z: np.ndarray) -> np.ndarray:
        """Axial standard deviation (m) at depths ``z`` (m)."""
        return self.sigma_a + self.sigma_b * (z - self.sigma_z0) ** 2

    def quantise(self, z: np.ndarray) -> np.ndarray:
        """Round depths (m, > 0) to the nearest representable disparity step."""
        if self.subpixel <= 0:
            return z
        steps = np.maximum(np.round(self.disparity_constant * self.subpixel / z), 1.0)
        return self.disparity_constant * self.subpixel / steps

    def edge_mask(self, depth: np.ndarray) -> np.ndarray:
        """(H, W) bool: valid pixels within one pixel of a depth discontinuity or of a missing return."""
        valid = depth > 0
        big = np.where(valid, depth, np.inf)
        jump = np.zeros_like(valid)
        for axis in (0, 1):
            a = np.take(big, range(0, big.shape[axis] - 1), axis=axis)
            b = np.take(big, range(1, big.shape[axis]), axis=axis)
            with np.errstate(invalid="ignore"):
                edge = np.abs(a - b) > self.edge_jump * np.minimum(a, b)
            lo = [slice(None)] * 2
            hi = [slice(None)] * 2
            lo[axis] = slice(0, big.shape[axis] - 1)
            hi[axis] = slice(1, big.shape[axis])
            jump[tuple(lo)] |= edge
            jump[tuple(hi)] |= edge
        return maximum_filter(jump, size=3) & valid

    def bias_field(self, shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
        """(H, W) float64 smooth random field of zero mean and unit standard deviation over the image."""
        h, w = shape
        cells = (self.bias_cells + 1, max(round(self.bias_cells * w / h), 1) + 1)
        field = zoom(rng.standard_normal(cells), (h / cells[0], w / cells[1]), order=3, mode="nearest", grid_mode=True)
        field = field[:h, :w] - field[:h, :w].mean()
        return field / max(field.std(), 1e-12)

    def apply(self, depth: np.ndarray, incidence_cos: np.ndarray, rng: np.random.Generator,
              bias: np.ndarray | None = None) -> np.ndarray:
        """Noisy copy of an ideal depth image.

        Args:
            depth: (H, W) float32 ideal z-depth (m), 0 where the ray missed.
            incidence_cos: (H, W) |cos| of the angle between the ray and the surface normal.
            rng: the only source of randomness.
            bias: (H, W) relative depth error of this frame (depth times 1 + bias), for example
                ``bias_sd`` times a :meth:`bias_field`; None: no bias.

        Returns:
            (H, W) float32 depth (m), 0 for dropped returns.
        """
        valid = (depth >= self.min_depth) & (depth <= self.max_depth)
        z = np.where(valid, depth, 1.0).astype(np.float64)
        if bias is not None:
            z = z * (1.0 + bias)
        angle = np.degrees(np.arccos(np.clip(incidence_cos, 0.0, 1.0)))
        p_graze = np.clip((angle - self.grazing_start) / (self.grazing_end - self.grazing_start), 0.0, 1.0)
        drop = rng.random(depth.shape) < np.maximum(p_graze, self.random_drop)
        drop |= self.edge_mask(np.where(valid, depth, 0.0)) & (rng.random(depth.shape) < self.edge_drop)
        z = self.quantise(np.maximum(z + rng.standard_normal(depth.shape) * self.sigma(z), 1e-3))
        return np.where(valid & ~drop, z, 0.0).astype(np.float32)
