"""Which laser rays return, and the range noise of those that do.

A ray that hits a surface at range r, at incidence angle theta, on a material of reflectivity rho
comes back with strength s = (rho / rho_ref) cos(theta)^k (max_range / r)^2: the received power
of a target of that reflectivity, scaled so that the reference target seen head-on is at the
detection threshold at ``max_range``. k = 1 is Lambert's law; rough outdoor surfaces (grass,
bark, leaves) scatter more light back at grazing angles, k = 0.5 by default. A return is detected
when s, jittered by a log-normal factor (speckle, sunlight), reaches the threshold 1, and is lost
at random with a small probability; returns nearer than ``min_range`` (the mount masks them) or
farther than ``max_range`` are dropped. So each surface has its own reach: dark ones (glass,
tyres, asphalt) and grazing ones are lost first, and the far side of a scene thins out before
``max_range``. Range noise is gaussian along the ray, sigma(r) = sigma_0 + sigma_per_m r.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class LaserReturns:
    """Parameters of the return model (metres).

    Attributes:
        min_range / max_range: working range (ETH's scans: no point nearer than about 0.6 m).
        reference_reflectivity: the target detected head-on out to ``max_range``.
        incidence_power: k of the strength's cos(theta)^k.
        jitter: standard deviation of the log of the strength's random factor (0: a sharp reach).
        random_drop: chance of losing any return.
        sigma_0 / sigma_per_m: range noise standard deviation sigma_0 + sigma_per_m r (5 mm + 1 mm/m:
            1 cm at 5 m, 2 cm at 15 m, a Hokuyo UTM-30LX's spread on matte targets).
    """

    min_range: float = 0.6
    max_range: float = 25.0
    reference_reflectivity: float = 0.9
    incidence_power: float = 0.5
    jitter: float = 0.3
    random_drop: float = 0.02
    sigma_0: float = 0.005
    sigma_per_m: float = 0.001

    def sigma(self, r: np.ndarray) -> np.ndarray:
        """Range noise standard deviation (m) at ranges ``r`` (m)."""
        return self.sigma_0 + self.sigma_per_m * np.asarray(r)

    def strength(self, r: np.ndarray, cos_incidence: np.ndarray, reflectivity: np.ndarray) -> np.ndarray:
        """The noise-free strength s of hits at ranges ``r`` with |cos| of incidence ``cos_incidence`` on ``reflectivity``."""
        cos = np.clip(cos_incidence, 0.0, 1.0)
        with np.errstate(divide="ignore"):
            return reflectivity / self.reference_reflectivity * cos ** self.incidence_power * (self.max_range / np.asarray(r)) ** 2

    def detected(self, r: np.ndarray, cos_incidence: np.ndarray, reflectivity: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """(R,) bool: which hits at ranges ``r`` (R,) with |cos| of incidence (R,) on surfaces of ``reflectivity`` (R,) return."""
        r = np.asarray(r, dtype=np.float64)
        with np.errstate(divide="ignore"):
            log_s = np.log(self.strength(r, cos_incidence, reflectivity))
        strong = log_s + self.jitter * rng.standard_normal(r.shape) >= 0
        kept = rng.random(r.shape) >= self.random_drop
        return (r >= self.min_range) & (r <= self.max_range) & strong & kept

    def noisy(self, r: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Ranges ``r`` (m) with gaussian noise of :meth:`sigma` added."""
        return r + rng.standard_normal(np.shape(r)) * self.sigma(r)
