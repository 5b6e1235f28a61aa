"""Outdoor props built at the origin (metres, z up, standing on z = 0): trees, bushes, buildings, walls,
fences, poles, benches, tables, vehicles, a pavilion, rocks and logs.

Every prop is a list of closed solids or small facet clouds, each with the reflectivity of its
material at the laser's wavelength (near infrared), and the discs of ground a scanner cannot stand on.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from ..scenes.layout import chair, table
from .shapes import about_x, box, frustum, in_ellipsoid, pose, prism_roof, pyramid_roof, rock, scatter_facets

#: Reflectivity range of each material (near-infrared Lambertian albedo), drawn once per prop and material.
MATERIALS: dict[str, tuple[float, float]] = {
    "grass": (0.35, 0.6), "soil": (0.15, 0.35), "asphalt": (0.08, 0.2), "leaves": (0.35, 0.65), "bark": (0.25, 0.45),
    "wood": (0.3, 0.55), "concrete": (0.35, 0.7), "plaster": (0.5, 0.85), "glass": (0.02, 0.08), "metal": (0.2, 0.6),
    "paint": (0.04, 0.8), "roof": (0.08, 0.4), "rock": (0.25, 0.5), "rubber": (0.02, 0.06),
}


#: Leaf facets of one crown at most (beyond it, facets grow instead).
MAX_LEAVES = 3000


class Shades:
    """One reflectivity per material for one prop (its surfaces of one material look alike), drawn on first use."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng, self.drawn = rng, {}

    def __call__(self, material: str) -> float:
        if material not in self.drawn:
            self.drawn[material] = float(self.rng.uniform(*MATERIALS[material]))
        return self.drawn[material]


@dataclass
class Prop:
    """One object.

    Attributes:
        parts: (vertices (V, 3) float64, faces (F, 3) int64, reflectivity) of each solid or facet cloud.
        footprint: (K, 3) float64 discs (x, y, radius) of ground, in metres, where no scanner may stand.
    """

    parts: list[tuple[np.ndarray, np.ndarray, float]] = field(default_factory=list)
    footprint: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))

    def add(self, mesh: trimesh.Trimesh, reflectivity: float) -> None:
        self.parts.append((np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64), reflectivity))

    def footprint_at(self, xy, yaw: float) -> np.ndarray:
        """The footprint discs of the prop turned by ``yaw`` about z and moved to ``xy``."""
        c, s = np.cos(yaw), np.sin(yaw)
        foot = self.footprint.copy()
        foot[:, :2] = foot[:, :2] @ np.array([[c, s], [-s, c]]) + np.asarray(xy)[:2]
        return foot

    def placed(self, xy, z: float, yaw: float) -> Prop:
        """A copy turned by ``yaw`` about z and moved so its origin is at (x, y, z)."""
        T = pose((xy[0], xy[1], z), yaw)
        return Prop([(v @ T[:3, :3].T + T[:3, 3], f, r) for v, f, r in self.parts], self.footprint_at(xy, yaw))


def _discs_along(length: float, radius: float, y: float = 0.0) -> np.ndarray:
    """Discs of ``radius`` every metre along x in [-length/2, length/2] at ``y``."""
    x = np.linspace(-length / 2, length / 2, max(int(np.ceil(length)) + 1, 2))
    return np.stack([x, np.full_like(x, y), np.full_like(x, radius)], axis=1)


def _tilted_box(extents, centre, tilt: float) -> trimesh.Trimesh:
    """A box turned by ``tilt`` radians about x (a backrest, a leg of an A-frame), centred on ``centre``."""
    return trimesh.creation.box(extents=np.asarray(extents, dtype=np.float64), transform=pose(centre) @ about_x(tilt))


def tree(rng: np.random.Generator, *, height: tuple[float, float] = (4.0, 12.0), foliage: float = 1.0, conifer: float = 0.25,
         crown_base: tuple[float, float] = (0.3, 0.6)) -> Prop:
    """A tree: a tapered, slightly leaning trunk, a few branches, and a crown of small leaf facets.

    ``foliage`` scales the leaf count (1: a summer crown; 0.3: an autumn one); ``conifer`` is the chance
    of a conical crown of short, drooping whorled branches instead of a rounded one; the crown starts at
    a share of the height drawn in ``crown_base``.
    """
    sh = Shades(rng)
    H = rng.uniform(*height)
    r0 = float(np.clip(rng.uniform(0.012, 0.03) * H, 0.06, 0.45))
    top = np.array([*rng.normal(0.0, 0.02 * H, 2), H])
    prop = Prop(footprint=np.array([[0.0, 0.0, r0 + 0.4]]))
    prop.add(frustum((0, 0, -0.4), top, r0 * 1.1, r0 * 0.25, sections=12), sh("bark"))
    base = rng.uniform(*crown_base) * H

    def along(z: float) -> np.ndarray:
        """The trunk's axis at height z."""
        return top * (z / H)

    if rng.random() < conifer:
        R = rng.uniform(0.12, 0.25) * H
        tips = []
        for z in np.linspace(base, 0.95 * H, int(rng.integers(5, 12))):
            reach = R * (H - z) / (H - base)
            whorl = int(rng.integers(3, 6))
            for a in rng.uniform(0, 2 * np.pi) + 2 * np.pi * np.arange(whorl) / whorl:
                tip = along(z) + reach * np.array([np.cos(a), np.sin(a), -0.25])
                prop.add(frustum(along(z), tip, 0.25 * r0, 0.05 * r0, sections=6), sh("bark"))
                tips.append(tip)
        u = rng.random(int(foliage * rng.uniform(80, 160) * R ** 2 * (H - base) / 3 + 50))
        z = H - (H - base) * u ** (1 / 3)  # uniform in the cone's volume
        rad = R * (H - z) / (H - base) * np.sqrt(rng.random(len(z)))
        a = rng.uniform(0, 2 * np.pi, len(z))
        centres = np.stack([rad * np.cos(a), rad * np.sin(a), z], 1) + np.outer(z / H, [top[0], top[1], 0.0])
    else:
        R = rng.uniform(0.15, 0.35) * H
        centre = along((base + H) / 2)
        radii = np.array([R, R * rng.uniform(0.8, 1.2), (H - base) / 2])
        tips = []
        for _ in range(int(rng.integers(3, 9))):
            z = rng.uniform(base, base + 0.6 * (H - base))
            a, up = rng.uniform(0, 2 * np.pi), rng.uniform(np.radians(20), np.radians(60))
            tip = along(z) + rng.uniform(0.5, 0.9) * R * np.array([np.cos(a) * np.cos(up), np.sin(a) * np.cos(up), np.sin(up)])
            prop.add(frustum(along(z), tip, 0.3 * r0, 0.1 * r0, sections=6), sh("bark"))
            tips.append(tip)
        count = int(foliage * rng.uniform(25, 60) * np.prod(radii) * 4.19 + 50)
        centres = in_ellipsoid(rng, count, centre, radii, shell=0.5)
    # a big crown gets fewer, larger facets (clumps of leaves) for the same cover, to bound the mesh
    grow = np.sqrt(max(len(centres) / MAX_LEAVES, 1.0))
    centres = centres[: MAX_LEAVES]
    tips = np.array(tips)
    clustered = tips[rng.integers(len(tips), size=len(centres) // 3)] + rng.normal(0.0, 0.35, (len(centres) // 3, 3))
    prop.add(scatter_facets(rng, np.vstack([centres, clustered]), (0.08 * grow, 0.25 * grow)), sh("leaves"))
    return prop


def bush(rng: np.random.Generator, *, length: float | None = None) -> Prop:
    """A bush (or, with ``length``, a hedge along x): a dense cluster of small facets on a few stems."""
    sh = Shades(rng)
    h = rng.uniform(0.4, 1.8)
    radii = np.array([length / 2 if length else rng.uniform(0.3, 1.2), rng.uniform(0.3, 1.0), h / 2])
    count = int(rng.uniform(150, 400) * np.prod(radii) * 4.19 + 60)
    prop = Prop(footprint=_discs_along(2 * radii[0], radii[1] + 0.2) if length else np.array([[0.0, 0.0, radii[:2].max() + 0.2]]))
    prop.add(scatter_facets(rng, in_ellipsoid(rng, count, (0, 0, h / 2), radii, shell=0.3), (0.05, 0.15)), sh("leaves"))
    for _ in range(int(rng.integers(2, 6))):
        tip = np.array([*rng.uniform(-0.6, 0.6, 2) * radii[:2], h * rng.uniform(0.5, 0.9)])
        prop.add(frustum((0, 0, -0.1), tip, 0.03, 0.01, sections=5), sh("bark"))
    return prop


def ground_cover(rng: np.random.Generator) -> Prop:
    """A patch of undergrowth (ferns, brambles, leaf litter): facets in a low layer over a disc 1-3.5 m across.

    Its footprint, where no scanner stands, is the inner part of the disc: scanners stand at its thin edge.
    """
    radius, h = rng.uniform(0.5, 1.75), rng.uniform(0.1, 0.6)
    count = int(rng.uniform(40, 160) * np.pi * radius ** 2)
    a, r = rng.uniform(0, 2 * np.pi, count), radius * np.sqrt(rng.random(count))
    centres = np.stack([r * np.cos(a), r * np.sin(a), h * rng.random(count) ** 1.5], axis=1)
    prop = Prop(footprint=np.array([[0.0, 0.0, 0.6 * radius]]))
    prop.add(scatter_facets(rng, centres, (0.05, 0.18)), Shades(rng)("leaves"))
    return prop


def perforated_wall(length: float, height: float, thickness: float, openings: list[tuple[float, float, float, float]]) -> list[trimesh.Trimesh]:
    """A wall along x in [-length/2, length/2], y in [-thickness, 0], z in [0, height], cut by openings
    (x0, x1, z0, z1): boxes over the solid parts of each vertical strip between opening edges."""
    xs = sorted({-length / 2, length / 2, *[c for o in openings for c in o[:2]]})
    parts = []
    for xa, xb in zip(xs[:-1], xs[1:]):
        mid = (xa + xb) / 2
        holes = sorted((z0, z1) for x0, x1, z0, z1 in openings if x0 < mid < x1)
        z = 0.0
        for z0, z1 in [*holes, (height, height)]:
            if z0 > z + 1e-6:
                parts.append(box((xb - xa, thickness, z0 - z), (mid, -thickness / 2, (z + z0) / 2)))
            z = max(z, z1)
    return parts


def _sides(W: float, D: float) -> tuple[tuple[float, float, float], ...]:
    """The four sides of a W x D footprint as (length, distance from the centre, yaw of the outward -y normal)."""
    return (W, D / 2, 0.0), (D, W / 2, np.pi / 2), (W, D / 2, np.pi), (D, W / 2, -np.pi / 2)


def _side_pose(offset: float, yaw: float) -> np.ndarray:
    """(4, 4) pose of a wall built along x with its outer face at y = 0, moved onto the side at ``offset`` facing ``yaw``."""
    return pose(Rotation.from_euler("z", yaw).apply([0.0, -offset, 0.0]), yaw)


def building(rng: np.random.Generator) -> Prop:
    """A house or block: a recessed core behind facades pierced by windows and a door, a flat or gable roof.

    The core (inset by the recess depth) shows only through the openings, so it carries the
    glass's reflectivity: most returns from windows are lost, as from real glass.
    """
    sh = Shades(rng)
    W, D = rng.uniform(5, 14), rng.uniform(4, 10)
    floors, floor_h = int(rng.integers(1, 4)), rng.uniform(2.8, 3.4)
    H = floors * floor_h + rng.uniform(0.2, 0.8)
    d = rng.uniform(0.12, 0.3)
    wall = sh("plaster") if rng.random() < 0.6 else sh("concrete")
    prop = Prop(footprint=np.array([[0.0, 0.0, np.hypot(W, D) / 2 + 0.5]]))
    prop.add(box((W - 2 * d, D - 2 * d, H), (0, 0, H / 2)), sh("glass"))
    door_side = int(rng.integers(4))
    for k, (length, offset, yaw) in enumerate(_sides(W, D)):
        n = max(int(length / rng.uniform(2.0, 3.5)), 1)
        ww, wh, sill = rng.uniform(0.8, 1.5), rng.uniform(1.0, 1.6), rng.uniform(0.8, 1.0)
        cols = (np.arange(n) + 0.5) * length / n - length / 2
        openings = [(c - ww / 2, c + ww / 2, f * floor_h + sill, f * floor_h + sill + wh) for f in range(floors) for c in cols]
        if k == door_side:
            c = cols[int(rng.integers(n))]
            openings = [o for o in openings if not (o[2] < floor_h and o[0] < c + 0.7 and o[1] > c - 0.7)]
            openings.append((c - 0.55, c + 0.55, 0.0, 2.2))
        T = _side_pose(offset, yaw) @ pose((0.0, d, 0.0))
        for part in perforated_wall(length, H, d, openings):
            prop.add(part.apply_transform(T), wall)
    if rng.random() < 0.5:
        prop.add(prism_roof(W, D, rng.uniform(1.0, 3.0), H, overhang=rng.uniform(0.2, 0.6)), sh("roof"))
    else:
        for length, offset, yaw in _sides(W, D):
            prop.add(box((length, 0.2, 0.6), (0.0, 0.1, H + 0.3)).apply_transform(_side_pose(offset, yaw)), wall)
        prop.add(box((W - 0.4, D - 0.4, 0.05), (0, 0, H + 0.02)), sh("roof"))
    return prop


def garden_wall(rng: np.random.Generator, length: float) -> Prop:
    """A free-standing wall along x, with piers and, sometimes, a gateway."""
    sh = Shades(rng)
    h, t = rng.uniform(0.8, 2.5), rng.uniform(0.2, 0.4)
    shade = sh("concrete") if rng.random() < 0.5 else sh("plaster")
    g = rng.uniform(-0.3, 0.3) * length
    gate = [(g - 0.6, g + 0.6, 0.0, h)] if rng.random() < 0.4 and length > 4 else []
    prop = Prop(footprint=_discs_along(length, t / 2 + 0.4))
    for part in perforated_wall(length, h, t, gate):
        prop.add(part.apply_translation((0, t / 2, 0)), shade)
    for x in np.arange(-length / 2, length / 2 + 1e-6, rng.uniform(2.0, 4.0)):
        if not any(x0 - t < x < x1 + t for x0, x1, _, _ in gate):
            prop.add(box((t + 0.1, t + 0.1, h + 0.15), (x, 0, (h + 0.15) / 2)), shade)
    return prop


def fence(rng: np.random.Generator, length: float) -> Prop:
    """A fence along x: posts with two or three rails, or a picket fence."""
    sh = Shades(rng)
    h = rng.uniform(0.9, 1.6)
    shade = sh("wood") if rng.random() < 0.6 else sh("metal")
    prop = Prop(footprint=_discs_along(length, 0.4))
    for x in np.arange(-length / 2, length / 2 + 1e-6, rng.uniform(1.8, 3.0)):
        prop.add(box((0.1, 0.1, h + 0.1), (x, 0, (h + 0.1) / 2 - 0.1)), shade)
    if rng.random() < 0.5:
        for z in np.linspace(0.25, h - 0.1, int(rng.integers(2, 4))):
            prop.add(box((length, 0.04, 0.08), (0, 0.07, z)), shade)
    else:
        w, gap = rng.uniform(0.06, 0.1), rng.uniform(0.04, 0.1)
        for z in (0.25, h - 0.2):
            prop.add(box((length, 0.04, 0.06), (0, 0.07, z)), shade)
        for x in np.arange(-length / 2, length / 2 - w, w + gap):
            prop.add(box((w, 0.02, h - 0.05), (x + w / 2, 0.1, (h - 0.05) / 2)), shade)
    return prop


def pole(rng: np.random.Generator) -> Prop:
    """A street lamp with an arm, a sign post, or a bollard."""
    sh = Shades(rng)
    prop = Prop(footprint=np.array([[0.0, 0.0, 0.35]]))
    kind = rng.choice(["lamp", "sign", "bollard"], p=[0.5, 0.3, 0.2])
    h = {"lamp": rng.uniform(3.5, 7.0), "sign": rng.uniform(2.0, 3.0), "bollard": rng.uniform(0.6, 1.0)}[kind]
    r = {"lamp": rng.uniform(0.06, 0.12), "sign": rng.uniform(0.03, 0.05), "bollard": rng.uniform(0.08, 0.15)}[kind]
    prop.add(frustum((0, 0, -0.2), (0, 0, h), r, r * 0.7, sections=12), sh("metal"))
    if kind == "lamp":
        reach = rng.uniform(0.5, 1.5)
        prop.add(frustum((0, 0, h - 0.3), (reach, 0, h), 0.04, 0.03, sections=6), sh("metal"))
        prop.add(box((0.5, 0.25, 0.15), (reach, 0, h - 0.05)), sh("paint"))
    elif kind == "sign":
        prop.add(box((0.03, rng.uniform(0.4, 0.9), rng.uniform(0.4, 0.9)), (0.04, 0, h - 0.3)), sh("paint"))
    return prop


def bench(rng: np.random.Generator) -> Prop:
    """A park bench: seat and backrest slats on two side frames."""
    sh = Shades(rng)
    L, seat = rng.uniform(1.4, 2.2), rng.uniform(0.42, 0.48)
    wood, frame = sh("wood"), sh("metal")
    prop = Prop(footprint=np.array([[0.0, 0.0, L / 2 + 0.3]]))
    for k in range(int(rng.integers(3, 5))):
        prop.add(box((L, 0.09, 0.035), (0, -0.2 + 0.11 * k, seat)), wood)
    back = rng.random() < 0.8
    for k in range(int(rng.integers(2, 4)) if back else 0):
        prop.add(_tilted_box((L, 0.03, 0.09), (0, -0.25 - 0.03 * k, seat + 0.15 + 0.12 * k), np.radians(-15)), wood)
    for sx in (-1, 1):
        x = sx * (L / 2 - 0.15)
        prop.add(box((0.06, 0.45, 0.05), (x, -0.02, seat - 0.04)), frame)
        for y in (-0.2, 0.18):
            prop.add(box((0.06, 0.06, seat - 0.04), (x, y, (seat - 0.04) / 2)), frame)
        if back:
            prop.add(_tilted_box((0.06, 0.05, 0.5), (x, -0.27, seat + 0.25), np.radians(-15)), frame)
    return prop


def picnic_table(rng: np.random.Generator) -> Prop:
    """A picnic table: a slatted top and two bench boards on A-frame legs."""
    sh = Shades(rng)
    L, top, seat = rng.uniform(1.5, 2.4), rng.uniform(0.72, 0.78), rng.uniform(0.42, 0.47)
    wood = sh("wood")
    prop = Prop(footprint=np.array([[0.0, 0.0, L / 2 + 0.6]]))
    for k in range(5):
        prop.add(box((L, 0.13, 0.04), (0, -0.3 + 0.15 * k, top)), wood)
    for y in (-0.6, 0.6):
        prop.add(box((L, 0.25, 0.04), (0, y, seat)), wood)
    for sx in (-1, 1):
        x = sx * (L / 2 - 0.25)
        prop.add(box((0.08, 1.5, 0.08), (x, 0, seat - 0.06)), wood)
        for sy in (-1, 1):
            prop.add(_tilted_box((0.08, 0.08, top / np.cos(0.45)), (x, sy * 0.3, top / 2), sy * 0.45), wood)
    return prop


def cafe_set(rng: np.random.Generator) -> Prop:
    """A café table with two to four chairs around it (the indoor generator's table and chairs)."""
    sh = Shades(rng)
    parts, _, ext = table(rng)
    prop = Prop(footprint=np.array([[0.0, 0.0, max(ext) / 2 + 0.8]]))
    for m in parts:
        prop.add(m, sh("metal"))
    for a in rng.uniform(0, 2 * np.pi) + 2 * np.pi * np.arange(int(rng.integers(2, 5))) / 4:
        for m in chair(rng):
            prop.add(m.apply_transform(pose((np.cos(a) * (max(ext) / 2 + 0.35), np.sin(a) * (max(ext) / 2 + 0.35), 0.0), a + np.pi / 2)), sh("wood"))
    return prop


def vehicle(rng: np.random.Generator) -> Prop:
    """A car or a van along x: body, glazed cabin (a sloped hull) and four wheels."""
    sh = Shades(rng)
    van = rng.random() < 0.3
    L, W = rng.uniform(3.8, 5.2), rng.uniform(1.65, 1.95)
    clearance, body = rng.uniform(0.25, 0.35), rng.uniform(0.55, 0.75)
    cabin_h = rng.uniform(0.9, 1.3) if van else rng.uniform(0.45, 0.6)
    prop = Prop(footprint=np.array([[x, 0.0, W / 2 + 0.5] for x in (-L / 3, 0.0, L / 3)]))
    prop.add(box((L, W, body), (0, 0, clearance + body / 2)), sh("paint"))
    z0, z1 = clearance + body, clearance + body + cabin_h
    front, rear = (L / 2 - 0.2, -L / 2 + 0.1) if van else (L * rng.uniform(0.1, 0.2), -L * rng.uniform(0.25, 0.35))
    slope = 0.4 if van else rng.uniform(0.5, 0.8)
    hull = [(x, sy * (W / 2 - 0.05), z0) for x in (front, rear) for sy in (-1, 1)]
    hull += [(x, sy * (W / 2 - 0.12), z1) for x in (front - slope, rear + 0.2) for sy in (-1, 1)]
    prop.add(trimesh.convex.convex_hull(np.array(hull)), sh("glass"))
    r = rng.uniform(0.3, 0.36)
    for x in (-L / 2 + 0.8, L / 2 - 0.8):
        for sy in (-1, 1):
            wheel = trimesh.creation.cylinder(radius=r, height=0.2, sections=16, transform=pose((x, sy * (W / 2 - 0.08), r)) @ about_x(np.pi / 2))
            prop.add(wheel, sh("rubber"))
    return prop


def pavilion(rng: np.random.Generator) -> Prop:
    """A gazebo: a raised floor, pillars on a regular polygon, a ring beam, a pyramid roof, railings and benches.

    The pillars and railings block the ground; the floor inside is open (a scanner may stand in it).
    """
    sh = Shades(rng)
    sides = int(rng.choice([4, 6, 8]))
    R, H = rng.uniform(2.5, 4.5), rng.uniform(2.3, 3.0)
    pr = rng.uniform(0.08, 0.2)
    yaw0 = rng.uniform(0, 2 * np.pi)
    a = yaw0 + 2 * np.pi * np.arange(sides) / sides
    ring = np.stack([R * np.cos(a), R * np.sin(a)], 1)
    wood, roof = (sh("wood"), sh("roof")) if rng.random() < 0.7 else (sh("concrete"), sh("metal"))
    floor = np.vstack([np.c_[ring * 1.05, np.full(sides, z)] for z in (-0.3, rng.uniform(0.05, 0.2))])
    prop = Prop(footprint=np.c_[ring, np.full(sides, pr + 0.35)])
    prop.add(trimesh.convex.convex_hull(floor), sh("concrete"))
    eave, rise = R * rng.uniform(1.15, 1.35), rng.uniform(1.0, 2.2)
    prop.add(pyramid_roof(eave, sides, rise, H + 0.25 + 0.12, yaw=yaw0), roof)
    for k in range(sides):  # rafters under the roof, from each pillar to the apex
        prop.add(frustum((*ring[k], H + 0.25), (0.0, 0.0, H + 0.25 + rise * (1 - R / eave)), 0.07, 0.05, sections=6), wood)
    entrances = set(rng.choice(sides, size=min(sides, int(rng.integers(1, 3))), replace=False).tolist())
    for k in range(sides):
        p, q = ring[k], ring[(k + 1) % sides]
        prop.add(frustum((*p, -0.1), (*p, H), pr, pr, sections=12), wood)
        mid, span = (p + q) / 2, float(np.linalg.norm(q - p))
        yaw = float(np.arctan2(*(q - p)[::-1]))
        prop.add(box((span, 0.15, 0.25), (*mid, H + 0.125), yaw), wood)
        if k not in entrances:
            prop.add(box((span, 0.06, 0.08), (*mid, 0.9), yaw), wood)
            prop.add(box((span, 0.04, 0.06), (*mid, 0.4), yaw), wood)
            inward = -mid / np.linalg.norm(mid)
            prop.add(box((span * 0.8, 0.4, 0.05), (*(mid + 0.35 * inward), 0.45), yaw), wood)
            prop.footprint = np.vstack([prop.footprint, [[*mid, 0.45]], [[*((p + mid) / 2), 0.45]], [[*((q + mid) / 2), 0.45]]])
    return prop


def boulder(rng: np.random.Generator) -> Prop:
    """A rock 0.3-1.5 m across."""
    size = rng.uniform(0.3, 1.5)
    prop = Prop(footprint=np.array([[0.0, 0.0, size / 2 + 0.3]]))
    prop.add(rock(rng, size), Shades(rng)("rock"))
    return prop


def log(rng: np.random.Generator) -> Prop:
    """A fallen trunk lying along x, or a stump."""
    sh = Shades(rng)
    r = rng.uniform(0.1, 0.35)
    if rng.random() < 0.3:
        h = rng.uniform(0.2, 0.8)
        prop = Prop(footprint=np.array([[0.0, 0.0, r + 0.3]]))
        prop.add(frustum((0, 0, -0.2), (0, 0, h), r * 1.2, r, sections=12), sh("bark"))
        return prop
    L = rng.uniform(2.0, 8.0)
    prop = Prop(footprint=_discs_along(L, r + 0.3))
    prop.add(frustum((-L / 2, 0, r * 0.8), (L / 2, 0, r * 0.5), r, r * 0.6, sections=12), sh("bark"))
    return prop
