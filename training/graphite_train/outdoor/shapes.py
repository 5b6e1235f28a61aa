"""Mesh building blocks of outdoor props (metres, z up): posed boxes, tapered cylinders, rocks, scattered facets."""

from __future__ import annotations

from functools import cache

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation


def pose(xyz=(0.0, 0.0, 0.0), yaw: float = 0.0) -> np.ndarray:
    """(4, 4) rigid transform: a turn of ``yaw`` radians about z, then a move to ``xyz``."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", yaw).as_matrix()
    T[:3, 3] = xyz
    return T


def about_x(angle: float) -> np.ndarray:
    """(4, 4) rotation by ``angle`` radians about x."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("x", angle).as_matrix()
    return T


def box(extents, centre, yaw: float = 0.0) -> trimesh.Trimesh:
    """A closed box of ``extents`` (3,) centred on ``centre`` (3,), turned by ``yaw`` about z."""
    return trimesh.creation.box(extents=np.asarray(extents, dtype=np.float64), transform=pose(centre, yaw))


@cache
def _frustum_template(sections: int) -> tuple[np.ndarray, np.ndarray]:
    """(cos, sin) of the ring angles (sections,) and the faces (4 sections, 3) of a closed tapered cylinder whose
    vertices are the two rings, then the two cap centres."""
    t = 2 * np.pi * np.arange(sections) / sections
    k = np.arange(sections)
    n = (k + 1) % sections
    top, bottom = sections + k, sections + n
    a, b = np.full(sections, 2 * sections), np.full(sections, 2 * sections + 1)
    faces = np.concatenate([np.stack(f, axis=1) for f in ((k, n, bottom), (k, bottom, top), (a, n, k), (b, top, bottom))])
    return np.stack([np.cos(t), np.sin(t)], axis=1), faces


def frustum(a, b, r_a: float, r_b: float, sections: int = 10) -> trimesh.Trimesh:
    """A closed tapered cylinder from point ``a`` (radius ``r_a``) to point ``b`` (radius ``r_b``): trunks, branches."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    x, y, z = (b - a) / max(float(np.linalg.norm(b - a)), 1e-12)
    # u: a unit vector across the axis; v = axis x u (written out: np.cross costs more than the rest here)
    u = np.array([0.0, z, -y]) if abs(x) < 0.9 else np.array([-z, 0.0, x])
    u /= np.linalg.norm(u)
    v = np.array([y * u[2] - z * u[1], z * u[0] - x * u[2], x * u[1] - y * u[0]])
    cs, faces = _frustum_template(sections)
    ring = cs @ np.stack([u, v])
    return trimesh.Trimesh(np.concatenate([a + r_a * ring, b + r_b * ring, a[None], b[None]]), faces, process=False)


def prism_roof(width: float, depth: float, rise: float, base_z: float, overhang: float = 0.0) -> trimesh.Trimesh:
    """A closed gable roof (a triangular prism, ridge along x) over a ``width`` x ``depth`` footprint centred on the origin."""
    w, d = width / 2 + overhang, depth / 2 + overhang
    pts = [(sx * w, sy * d, base_z) for sx in (-1, 1) for sy in (-1, 1)] + [(sx * w, 0.0, base_z + rise) for sx in (-1, 1)]
    return trimesh.convex.convex_hull(np.array(pts))


def pyramid_roof(radius: float, sides: int, rise: float, base_z: float, yaw: float = 0.0) -> trimesh.Trimesh:
    """A closed pyramid roof on a regular ``sides``-gon of circumradius ``radius`` at height ``base_z``."""
    a = yaw + 2 * np.pi * np.arange(sides) / sides
    ring = np.stack([radius * np.cos(a), radius * np.sin(a), np.full(sides, base_z)], axis=1)
    return trimesh.convex.convex_hull(np.vstack([ring, [0.0, 0.0, base_z + rise]]))


def rock(rng: np.random.Generator, size: float) -> trimesh.Trimesh:
    """A closed lumpy rock about ``size`` metres across, resting on z = 0 (its lower fifth below, to sit in the ground)."""
    m = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
    lumps = rng.normal(0.0, 1.0, (6, 3))
    v = m.vertices
    bulge = 1.0 + 0.12 * np.tanh(v @ lumps.T).sum(axis=1) / 2
    v = v * bulge[:, None] * (size / 2) * rng.uniform([0.8, 0.6, 0.35], [1.2, 1.0, 0.7])
    v[:, 2] -= v[:, 2].min() + 0.2 * np.ptp(v[:, 2])
    return trimesh.Trimesh(v, m.faces, process=False)


def scatter_facets(rng: np.random.Generator, centres: np.ndarray, size: tuple[float, float], quads: float = 0.5) -> trimesh.Trimesh:
    """Small flat facets (leaves, twigs) at ``centres`` (K, 3), each randomly oriented: an open, single-layer surface.

    Each facet is a square (two triangles) with probability ``quads``, else a triangle, of side
    drawn uniformly in ``size`` (m). Two scans see different facets of a crown, and see each one
    at a different angle, as a laser sees real foliage.
    """
    k = len(centres)
    normal = rng.normal(size=(k, 3))
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    u = np.cross(normal, rng.normal(size=(k, 3)))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = np.cross(normal, u)
    h = (rng.uniform(*size, k) / 2)[:, None]
    corners = np.stack([centres - h * u - h * v, centres + h * u - h * v, centres + h * u + h * v, centres - h * u + h * v], axis=1)
    is_quad = rng.random(k) < quads
    base = 4 * np.arange(k)[:, None]
    first = base + np.array([0, 1, 2])
    second = (base + np.array([0, 2, 3]))[is_quad]
    return trimesh.Trimesh(corners.reshape(-1, 3), np.vstack([first, second]), process=False)


def in_ellipsoid(rng: np.random.Generator, count: int, centre, radii, shell: float = 0.0) -> np.ndarray:
    """(count, 3) points uniform in an axis-aligned ellipsoid; ``shell`` in [0, 1) keeps them out of the inner
    ``shell`` of its radius (crowns whose leaves sit near the outside)."""
    d = rng.normal(size=(count, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = (shell ** 3 + (1 - shell ** 3) * rng.random(count)) ** (1 / 3)
    return np.asarray(centre) + d * r[:, None] * np.asarray(radii)
