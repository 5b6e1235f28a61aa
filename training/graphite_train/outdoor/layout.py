"""Outdoor scenes: props placed on a terrain, merged into one mesh with a reflectivity per triangle.

Kinds: ``"park"`` (like ETH's gazebo: open grass, a pavilion, scattered trees, benches, lamps, a
building or a fence at the edge), ``"forest"`` (like ETH's wood: dense trunks under high crowns,
bushes, logs and rocks on uneven ground) and ``"yard"`` (buildings, walls, fences, parked vehicles,
poles and a few trees around an open square).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import trimesh
from scipy.ndimage import gaussian_filter

from . import props
from .props import MATERIALS, Prop
from .terrain import Terrain, make_terrain

#: Scene kinds: (half side of the ground in m, radius of the area the scanner walks in, terrain options).
SCENE_KINDS: dict[str, tuple[float, float, dict]] = {
    "park": (26.0, 6.0, dict(slope_deg=3.0, bumps=0.15, bump_scale=6.0, roughness=0.02)),
    "forest": (24.0, 9.0, dict(slope_deg=8.0, bumps=0.35, bump_scale=4.0, roughness=0.05)),
    "yard": (26.0, 8.0, dict(slope_deg=1.5, bumps=0.05, bump_scale=8.0, roughness=0.01)),
}
#: The ground's material in each kind.
GROUND = {"park": "grass", "forest": "soil", "yard": "asphalt"}


@dataclass
class OutdoorScene:
    """One scene (metres, z up, the ground near the origin at z = 0).

    Attributes:
        mesh: every surface as one triangle mesh (F faces).
        reflectivity: (F,) float32 reflectivity of each face's material (0-1).
        terrain: the ground (its height field).
        obstacles: (K, 3) float64 discs (x, y, radius) no scanner stands in.
        walk_radius: the scanner's path stays within this distance of the origin (m).
        kind: a key of :data:`SCENE_KINDS`.
    """

    mesh: trimesh.Trimesh
    reflectivity: np.ndarray
    terrain: Terrain
    obstacles: np.ndarray
    walk_radius: float
    kind: str


class _Placer:
    """Puts props on the terrain at free spots: their footprints may not overlap those placed before.

    ``taken``: the footprints props may not overlap; ``blocked``: those and the footprints of props placed
    anywhere (undergrowth), where no scanner stands.
    """

    def __init__(self, rng: np.random.Generator, terrain: Terrain) -> None:
        self.rng, self.terrain = rng, terrain
        self.props: list[Prop] = []
        self.taken = self.blocked = np.zeros((0, 3))

    def free(self, foot: np.ndarray) -> bool:
        """True when none of the discs ``foot`` (K, 3) overlaps a disc already taken."""
        if not len(self.taken) or not len(foot):
            return True
        gap = np.linalg.norm(foot[:, None, :2] - self.taken[None, :, :2], axis=2) - foot[:, None, 2] - self.taken[None, :, 2]
        return bool(gap.min() > 0)

    def put(self, make: Callable[[np.random.Generator], Prop], ring: tuple[float, float], tries: int = 12, keep_clear: bool = True) -> bool:
        """Place one prop from ``make``, turned at random, at a random spot between ``ring`` radii of the origin where its
        footprint is free (any spot with ``keep_clear=False``); False when ``tries`` spots were all taken."""
        prop = make(self.rng)
        for _ in range(tries):
            a, r = self.rng.uniform(0, 2 * np.pi), np.sqrt(self.rng.uniform(ring[0] ** 2, ring[1] ** 2))
            xy = np.array([r * np.cos(a), r * np.sin(a)])
            turn = self.rng.uniform(0, 2 * np.pi)
            foot = prop.footprint_at(xy, turn)
            if keep_clear and not self.free(foot):
                continue
            # stand on the lowest ground under the footprint so nothing floats on a slope
            ground = self.terrain.height_at(np.vstack([foot[:, :2], xy])).min()
            self.props.append(prop.placed(xy, float(ground), turn))
            self.blocked = np.vstack([self.blocked, foot])
            if keep_clear:
                self.taken = np.vstack([self.taken, foot])
            return True
        return False

    def scatter(self, make, count: tuple[int, int], ring: tuple[float, float], **kw) -> None:
        for _ in range(int(self.rng.integers(count[0], count[1] + 1))):
            self.put(make, ring, **kw)


def _long(make, length: tuple[float, float]):
    """A builder of props along x (walls, fences, hedges) with a length drawn in ``length``."""
    return lambda rng: make(rng, float(rng.uniform(*length)))


def _furnish_park(p: _Placer) -> None:
    p.put(props.pavilion, (0.0, 1.5))
    p.scatter(lambda rng: props.tree(rng, height=(5.0, 14.0), foliage=rng.uniform(0.7, 1.3), conifer=0.2, crown_base=(0.1, 0.35)),
              (16, 32), (4.0, 20.0))
    p.scatter(props.bush, (30, 60), (2.5, 16.0))
    p.scatter(lambda rng: props.bush(rng, length=float(rng.uniform(3, 10))), (4, 10), (4.0, 16.0))
    p.scatter(props.ground_cover, (0, 8), (3.0, 20.0), keep_clear=False)
    p.scatter(props.bench, (3, 8), (3.0, 14.0))
    p.scatter(props.picnic_table, (0, 3), (5.0, 14.0))
    p.scatter(props.cafe_set, (0, 2), (5.0, 14.0))
    p.scatter(props.pole, (3, 9), (4.0, 18.0))
    p.scatter(props.boulder, (0, 4), (4.0, 20.0))
    p.scatter(_long(props.fence, (6.0, 16.0)), (0, 2), (14.0, 22.0))
    p.scatter(props.building, (0, 2), (15.0, 22.0))
    p.scatter(props.vehicle, (0, 2), (12.0, 20.0))


def _furnish_forest(p: _Placer) -> None:
    # autumn-thin crowns over dense undergrowth, saplings and bushes: most returns within 10 m, little bare ground
    p.scatter(lambda rng: props.tree(rng, height=(7.0, 18.0), foliage=rng.uniform(0.1, 0.35), conifer=0.3, crown_base=(0.35, 0.6)),
              (200, 320), (0.0, 24.0), tries=4)
    p.scatter(lambda rng: props.tree(rng, height=(1.5, 5.0), foliage=rng.uniform(0.3, 0.8), conifer=0.3, crown_base=(0.1, 0.4)),
              (100, 200), (0.0, 22.0), tries=4)
    p.scatter(props.bush, (100, 180), (0.0, 22.0), tries=4)
    p.scatter(props.ground_cover, (160, 300), (0.0, 22.0), keep_clear=False)
    p.scatter(props.log, (4, 12), (0.0, 22.0))
    p.scatter(props.boulder, (3, 12), (0.0, 22.0))
    p.scatter(_long(props.fence, (5.0, 12.0)), (0, 1), (6.0, 18.0))
    p.scatter(props.bench, (0, 2), (2.0, 12.0))


def _furnish_yard(p: _Placer) -> None:
    p.scatter(props.building, (3, 6), (11.0, 22.0))
    p.scatter(_long(props.garden_wall, (4.0, 14.0)), (1, 4), (6.0, 18.0))
    p.scatter(_long(props.fence, (5.0, 14.0)), (0, 3), (6.0, 20.0))
    p.scatter(props.vehicle, (2, 7), (4.0, 16.0))
    p.scatter(props.pole, (4, 10), (3.0, 16.0))
    p.scatter(lambda rng: props.tree(rng, height=(4.0, 10.0), foliage=rng.uniform(0.6, 1.2)), (2, 8), (4.0, 20.0))
    p.scatter(props.bush, (2, 8), (4.0, 18.0))
    p.scatter(props.bench, (1, 5), (2.0, 12.0))
    p.scatter(props.cafe_set, (0, 2), (3.0, 12.0))
    p.scatter(props.boulder, (0, 3), (3.0, 16.0))


_FURNISH = {"park": _furnish_park, "forest": _furnish_forest, "yard": _furnish_yard}


def ground_reflectivity(rng: np.random.Generator, terrain_mesh: trimesh.Trimesh, material: str) -> np.ndarray:
    """(F,) reflectivity of the ground's faces: the material's range, varying smoothly over metres (patches of wear, moss, leaf litter)."""
    lo, hi = MATERIALS[material]
    c = terrain_mesh.triangles_center[:, :2]
    cells = rng.uniform(size=(16, 16))
    field = gaussian_filter(cells, 1.5, mode="wrap")
    span = np.ptp(c, axis=0).max() + 1e-9
    ij = np.clip(((c - c.min(axis=0)) / span * 15.999).astype(int), 0, 15)
    v = field[ij[:, 1], ij[:, 0]]
    v = (v - v.min()) / max(np.ptp(v), 1e-12)
    return (lo + (hi - lo) * v).astype(np.float32)


def make_scene(rng: np.random.Generator, kind: str = "park", *, terrain_step: float = 0.25) -> OutdoorScene:
    """A random scene of ``kind`` (a key of :data:`SCENE_KINDS`), ``rng`` its only source of randomness."""
    half, walk, ground_opts = SCENE_KINDS[kind]
    terrain = make_terrain(rng, half, step=terrain_step, **ground_opts)
    placer = _Placer(rng, terrain)
    _FURNISH[kind](placer)
    ground = terrain.mesh()
    parts = [(ground.vertices, ground.faces, ground_reflectivity(rng, ground, GROUND[kind]))]
    parts += [part for prop in placer.props for part in prop.parts]
    offsets = np.cumsum([0] + [len(v) for v, _, _ in parts[:-1]])
    mesh = trimesh.Trimesh(np.vstack([v for v, _, _ in parts]), np.vstack([f + o for (_, f, _), o in zip(parts, offsets)]), process=False)
    reflectivity = np.concatenate([np.broadcast_to(np.float32(r), (len(f),)) for _, f, r in parts])
    return OutdoorScene(mesh=mesh, reflectivity=reflectivity, terrain=terrain, obstacles=placer.blocked, walk_radius=walk, kind=kind)
