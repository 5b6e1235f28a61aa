"""Laser scan patterns: the ray directions of one scan in the sensor's frame (x forward, y left, z up).

Two kinds: a 2D line scanner on a tilting mount (a Hokuyo UTM-30LX nodding, as in the ETH
datasets: each tilt step sweeps one plane, so the points lie on a fan of lines), and a spinning
multi-beam lidar (each beam sweeps a cone, so the points lie on rings). The density of points on
a surface falls with range because the rays fan out at fixed angular steps.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class TiltingScanner:
    """A line scanner whose scan plane is tilted step by step about the sensor's y axis.

    At tilt 0 the scan plane is horizontal; the ray at in-plane angle a (0 straight ahead) of the
    plane at tilt b points along (cos a cos b, sin a, cos a sin b): ahead it rises by b, sideways it
    stays level, behind it falls by b.

    Attributes:
        fov_deg: in-plane field of view, centred ahead (270: a Hokuyo; the rest, behind, is blind).
        step_deg: in-plane angular step (0.25: a Hokuyo UTM-30LX).
        tilt_deg: (lowest, highest) tilt of the plane (degrees; up is positive).
        tilt_step_deg: tilt between consecutive lines.
    """

    fov_deg: float = 270.0
    step_deg: float = 0.25
    tilt_deg: tuple[float, float] = (-25.0, 65.0)
    tilt_step_deg: float = 1.0

    def directions(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Unit ray directions (R, 3) float64 and the tilt of each ray's scan plane (R,) in radians.

        The plane at tilt b has the normal (-sin b, 0, cos b). The sweep starts at a random fraction
        of a step, so two scans from one place hit different spots.
        """
        a = np.radians(np.arange(-self.fov_deg / 2, self.fov_deg / 2 + 1e-9, self.step_deg))
        lo, hi = self.tilt_deg
        b = np.radians(np.arange(lo + rng.uniform(0, self.tilt_step_deg), hi + 1e-9, self.tilt_step_deg))
        A, B = np.meshgrid(a, b)
        d = np.stack([np.cos(A) * np.cos(B), np.sin(A), np.cos(A) * np.sin(B)], axis=-1).reshape(-1, 3)
        return d, B.reshape(-1)


@dataclass(frozen=True)
class SpinningLidar:
    """A multi-beam lidar spinning about its z axis (a Velodyne- or Ouster-like sensor).

    Attributes:
        beams: number of lasers, at elevations spread evenly over ``elevation_deg``.
        elevation_deg: (lowest, highest) beam elevation (degrees).
        step_deg: azimuth step of one revolution.
    """

    beams: int = 32
    elevation_deg: tuple[float, float] = (-25.0, 15.0)
    step_deg: float = 0.2

    def elevations(self) -> np.ndarray:
        """(beams,) beam elevations in radians, lowest first."""
        return np.radians(np.linspace(*self.elevation_deg, self.beams))

    def directions(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Unit ray directions (R, 3) float64 and the elevation of each ray's beam (R,) in radians
        (the revolution starts at a random azimuth)."""
        az = np.radians(np.arange(0.0, 360.0, self.step_deg) + rng.uniform(0, self.step_deg))
        E, A = np.meshgrid(self.elevations(), az, indexing="ij")
        d = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], axis=-1).reshape(-1, 3)
        return d, E.reshape(-1)


Scanner = TiltingScanner | SpinningLidar
#: Scanner kinds of :func:`draw_scanner`.
SCANNER_KINDS = ("tilting", "spinning")


def draw_scanner(rng: np.random.Generator, kind: str) -> Scanner:
    """A scanner of ``kind`` with settings drawn around real sensors.

    ``"tilting"``: a Hokuyo (270 degrees, 0.25 degree steps) nodding from 8-15 degrees down to
    50-85 degrees up in steps of 0.35-0.6 degrees (the ETH scans' density and elevations: their
    lowest 1 % of points lie 6-11 degrees below the horizon, their highest 1 % 50-80 degrees above). ``"spinning"``: 16, 32 or 64 beams over the field
    of a VLP-16, an HDL-32 or an OS1-64, 0.1-0.4 degree azimuth steps (16 beams: the finer steps).
    """
    if kind == "tilting":
        return TiltingScanner(tilt_deg=(-rng.uniform(8, 15), rng.uniform(50, 85)), tilt_step_deg=rng.uniform(0.35, 0.6))
    if kind == "spinning":
        beams = int(rng.choice([16, 32, 64]))
        field = {16: (-15.0, 15.0), 32: (-30.0, 10.0), 64: (-22.5, 22.5)}[beams]
        step = {16: rng.uniform(0.1, 0.2), 32: rng.uniform(0.15, 0.3), 64: rng.uniform(0.2, 0.4)}[beams]
        return SpinningLidar(beams=beams, elevation_deg=field, step_deg=step)
    raise ValueError(f"unknown scanner kind {kind!r}; kinds: {', '.join(SCANNER_KINDS)}")
