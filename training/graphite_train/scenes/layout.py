"""Procedural indoor rooms: floor, walls with doorways, furniture and clutter, in metres (z up).

Everything is built from trimesh primitives and from unit-normalised object meshes rescaled to
real sizes, then concatenated into one triangle mesh for ray casting.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

#: Room footprint (m) and height ranges.
ROOM_SIZE = (2.5, 5.0)
ROOM_HEIGHT = (2.4, 3.0)
WALL_THICKNESS = 0.1
DOOR_WIDTH = (0.8, 1.0)
DOOR_HEIGHT = (2.0, 2.15)
#: Default numbers of furniture pieces and of clutter objects per room (inclusive ranges).
FURNITURE_COUNT = (8, 14)
CLUTTER_COUNT = (25, 50)
#: Longest side of a clutter object (m).
CLUTTER_SIZE = (0.08, 0.45)
#: Furniture of the shipped generator, and the chance of each piece.
MIXED_FURNITURE = {"table": 0.25, "chair": 0.2, "cabinet": 0.3, "sofa": 0.1, "counter": 0.15}
#: Rooms of the kinds 3DMatch holds: the chance of each piece of furniture in each kind.
ROOM_KINDS = {
    "mixed": MIXED_FURNITURE,
    "kitchen": {"counter": 0.35, "cabinet": 0.2, "appliance": 0.2, "table": 0.15, "chair": 0.1},
    "office": {"desk": 0.35, "chair": 0.2, "bookshelf": 0.2, "cabinet": 0.15, "table": 0.1},
    "bedroom": {"bed": 0.2, "cabinet": 0.25, "desk": 0.15, "bookshelf": 0.15, "chair": 0.15, "sofa": 0.1},
    "hotel": {"bed": 0.25, "desk": 0.2, "chair": 0.2, "cabinet": 0.2, "sofa": 0.15},
    "lab": {"table": 0.3, "cabinet": 0.25, "bookshelf": 0.15, "desk": 0.15, "appliance": 0.05, "chair": 0.1},
    "living": {"sofa": 0.25, "table": 0.2, "bookshelf": 0.2, "cabinet": 0.2, "chair": 0.15},
}


@dataclass
class Room:
    """One scene.

    Attributes:
        mesh: all surfaces as one trimesh (metres, z up, floor at z = 0, room centred on the origin).
        size: (3,) float64 inner width, depth and height.
    """

    mesh: trimesh.Trimesh
    size: np.ndarray


def _box(extents, centre, yaw: float = 0.0) -> trimesh.Trimesh:
    m = trimesh.creation.box(extents=np.asarray(extents, dtype=np.float64))
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", yaw).as_matrix()
    T[:3, 3] = centre
    return m.apply_transform(T)


def _place(parts: list[trimesh.Trimesh], xy, yaw: float, z: float = 0.0) -> list[trimesh.Trimesh]:
    """Rotate a piece of furniture built at the origin by ``yaw`` and move it to ``(x, y, z)``."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", yaw).as_matrix()
    T[:3, 3] = (xy[0], xy[1], z)
    return [p.apply_transform(T) for p in parts]


def wall_with_doors(length: float, height: float, doors: list[tuple[float, float, float]]) -> list[trimesh.Trimesh]:
    """A wall along x in [-length/2, length/2] at y = 0, cut by doorways (centre x, width, height)."""
    parts, x0 = [], -length / 2
    for cx, w, h in sorted(doors):
        if cx - w / 2 > x0:
            seg = cx - w / 2 - x0
            parts.append(_box((seg, WALL_THICKNESS, height), (x0 + seg / 2, 0, height / 2)))
        parts.append(_box((w, WALL_THICKNESS, height - h), (cx, 0, h + (height - h) / 2)))  # lintel
        x0 = cx + w / 2
    if length / 2 > x0:
        seg = length / 2 - x0
        parts.append(_box((seg, WALL_THICKNESS, height), (x0 + seg / 2, 0, height / 2)))
    return parts


def table(rng: np.random.Generator) -> tuple[list[trimesh.Trimesh], float, np.ndarray]:
    """A table at the origin; returns parts, top height and top extents (x, y)."""
    w, d, h = rng.uniform(0.6, 1.6), rng.uniform(0.5, 0.9), rng.uniform(0.7, 0.78)
    t, leg = rng.uniform(0.025, 0.05), rng.uniform(0.04, 0.07)
    parts = [_box((w, d, t), (0, 0, h - t / 2))]
    round_legs = rng.random() < 0.4
    for sx in (-1, 1):
        for sy in (-1, 1):
            c = (sx * (w / 2 - leg), sy * (d / 2 - leg), (h - t) / 2)
            if round_legs:
                parts.append(trimesh.creation.cylinder(radius=leg / 2, height=h - t, sections=12).apply_translation(c))
            else:
                parts.append(_box((leg, leg, h - t), c))
    return parts, h, np.array([w, d])


def chair(rng: np.random.Generator) -> list[trimesh.Trimesh]:
    """A chair at the origin, backrest towards -y."""
    s, h, leg = rng.uniform(0.4, 0.5), rng.uniform(0.42, 0.48), 0.035
    parts = [_box((s, s, 0.04), (0, 0, h))]
    for sx in (-1, 1):
        for sy in (-1, 1):
            parts.append(_box((leg, leg, h), (sx * (s / 2 - leg), sy * (s / 2 - leg), h / 2)))
    back = rng.uniform(0.35, 0.5)
    parts.append(_box((s, 0.03, back), (0, -s / 2 + 0.015, h + back / 2)))
    return parts


def cabinet(rng: np.random.Generator) -> tuple[list[trimesh.Trimesh], float, np.ndarray]:
    """A closed cabinet or an open shelf (front towards +y); returns parts, top height, top extents."""
    w, d, h = rng.uniform(0.5, 1.8), rng.uniform(0.3, 0.6), rng.uniform(0.5, 2.0)
    if rng.random() < 0.5:
        parts = [_box((w, d, h), (0, 0, h / 2))]
        for k in range(int(rng.integers(1, 4))):  # drawer edges and handles as thin strips on the front
            z = h * (k + 1) / 4
            parts.append(_box((w * 0.9, 0.01, 0.015), (0, d / 2 + 0.005, z)))
        return parts, h, np.array([w, d])
    t = 0.02
    parts = [_box((t, d, h), (-w / 2 + t / 2, 0, h / 2)), _box((t, d, h), (w / 2 - t / 2, 0, h / 2)),
             _box((w, t, h), (0, -d / 2 + t / 2, h / 2))]
    shelves = int(rng.integers(2, 6))
    for k in range(shelves + 1):
        parts.append(_box((w, d, t), (0, 0, t / 2 + k * (h - t) / shelves)))
    return parts, h, np.array([w, d])


def sofa(rng: np.random.Generator) -> list[trimesh.Trimesh]:
    """A sofa or bed: a seat block, a backrest and optional arms (backrest towards -y)."""
    w, d = rng.uniform(1.2, 2.2), rng.uniform(0.8, 1.6)
    seat = rng.uniform(0.35, 0.5)
    parts = [_box((w, d, seat), (0, 0, seat / 2)), _box((w, 0.2, seat + 0.4), (0, -d / 2 + 0.1, (seat + 0.4) / 2))]
    if rng.random() < 0.6:
        for sx in (-1, 1):
            parts.append(_box((0.18, d, seat + 0.2), (sx * (w / 2 - 0.09), 0, (seat + 0.2) / 2)))
    return parts


def counter(rng: np.random.Generator, length: float) -> tuple[list[trimesh.Trimesh], float, np.ndarray]:
    """A kitchen counter (front towards +y) with a plinth, a top overhang and optional wall units."""
    d, h = rng.uniform(0.55, 0.65), rng.uniform(0.86, 0.92)
    parts = [_box((length, d - 0.05, h - 0.1), (0, -0.025, 0.1 + (h - 0.14) / 2)),
             _box((length, d - 0.1, 0.1), (0, -0.05, 0.05)), _box((length, d, 0.04), (0, 0, h - 0.02))]
    if rng.random() < 0.6:
        parts.append(_box((length, 0.35, 0.7), (0, -d / 2 + 0.175, h + 0.55 + 0.35)))
    return parts, h, np.array([length, d])


def bed(rng: np.random.Generator) -> tuple[list[trimesh.Trimesh], float, np.ndarray]:
    """A bed (headboard towards -y): frame, mattress, headboard, pillows; returns parts, mattress top, extents."""
    w, d = rng.uniform(0.9, 1.8), rng.uniform(1.9, 2.1)
    frame, mattress = rng.uniform(0.2, 0.35), rng.uniform(0.15, 0.25)
    top = frame + mattress
    parts = [_box((w, d, frame), (0, 0, frame / 2)), _box((w - 0.04, d - 0.04, mattress), (0, 0.01, frame + mattress / 2)),
             _box((w + 0.04, 0.06, top + rng.uniform(0.3, 0.7)), (0, -d / 2 - 0.03, (top + 0.5) / 2))]
    for k in range(1 if w < 1.2 else 2):
        cx = 0.0 if w < 1.2 else (k - 0.5) * w / 2
        pillow = trimesh.creation.capsule(height=rng.uniform(0.3, 0.5), radius=rng.uniform(0.05, 0.08))
        pillow.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, (0, 1, 0)))
        parts.append(pillow.apply_translation((cx, -d / 2 + 0.25, top + 0.05)))
    return parts, top, np.array([w, d])


def desk(rng: np.random.Generator) -> tuple[list[trimesh.Trimesh], float, np.ndarray]:
    """A desk on panel legs (front towards +y) with a monitor and a keyboard; returns parts, top height, extents."""
    w, d, h = rng.uniform(1.0, 1.8), rng.uniform(0.6, 0.8), rng.uniform(0.72, 0.76)
    parts = [_box((w, d, 0.03), (0, 0, h - 0.015))]
    for sx in (-1, 1):
        parts.append(_box((0.03, d - 0.05, h - 0.03), (sx * (w / 2 - 0.03), 0, (h - 0.03) / 2)))
    if rng.random() < 0.5:
        parts.append(_box((0.45, d - 0.1, h - 0.1), (w / 2 - 0.3, 0, (h - 0.1) / 2)))  # a drawer unit
    for _ in range(int(rng.integers(1, 3))):
        mw, mh, x = rng.uniform(0.45, 0.65), rng.uniform(0.28, 0.4), rng.uniform(-0.25, 0.25) * w
        stand = rng.uniform(0.08, 0.15)
        parts += [_box((0.2, 0.15, 0.01), (x, -d / 2 + 0.15, h + 0.005)), _box((0.04, 0.02, stand), (x, -d / 2 + 0.15, h + stand / 2)),
                  _box((mw, 0.03, mh), (x, -d / 2 + 0.13, h + stand + mh / 2))]
    parts.append(_box((0.44, 0.14, 0.025), (rng.uniform(-0.2, 0.2) * w, 0.05, h + 0.0125)))
    return parts, h, np.array([w, d])


def bookshelf(rng: np.random.Generator) -> tuple[list[trimesh.Trimesh], float, np.ndarray]:
    """An open bookcase (front towards +y) whose shelves hold rows of books; returns parts, top height, extents."""
    w, d, h = rng.uniform(0.6, 1.6), rng.uniform(0.25, 0.4), rng.uniform(1.0, 2.2)
    t, shelves = 0.02, int(rng.integers(3, 7))
    parts = [_box((t, d, h), (-w / 2 + t / 2, 0, h / 2)), _box((t, d, h), (w / 2 - t / 2, 0, h / 2)),
             _box((w, t, h), (0, -d / 2 + t / 2, h / 2))]
    gap = (h - t) / shelves
    for k in range(shelves + 1):
        parts.append(_box((w, d, t), (0, 0, t / 2 + k * gap)))
    for k in range(shelves):
        x, z = -w / 2 + t, t + k * gap
        while rng.random() < 0.9:
            bw = rng.uniform(0.015, 0.06)
            if x + bw > w / 2 - t:
                break
            bh, bd = rng.uniform(0.5, 0.92) * (gap - t), rng.uniform(0.6, 0.95) * d
            parts.append(_box((bw, bd, bh), (x + bw / 2, -d / 2 + t + bd / 2, z + bh / 2)))
            x += bw + (rng.uniform(0.05, 0.3) if rng.random() < 0.1 else 0.002)
    return parts, h, np.array([w, d])


def appliance(rng: np.random.Generator) -> tuple[list[trimesh.Trimesh], float, np.ndarray]:
    """A fridge, or a stove / washing machine with a round door (front towards +y); returns parts, top height, extents."""
    if rng.random() < 0.5:
        w, d, h = rng.uniform(0.55, 0.9), rng.uniform(0.6, 0.75), rng.uniform(1.5, 2.0)
        split = rng.uniform(0.55, 0.7) * h
        parts = [_box((w, d, split - 0.01), (0, 0, (split - 0.01) / 2)), _box((w, d, h - split), (0, 0, split + (h - split) / 2))]
        for z in (split - 0.2, split + 0.2):
            parts.append(_box((0.03, 0.04, 0.3), (w / 2 - 0.08, d / 2 + 0.02, z)))
        return parts, h, np.array([w, d])
    w, d, h = 0.6, rng.uniform(0.55, 0.65), rng.uniform(0.82, 0.9)
    parts = [_box((w, d, h), (0, 0, h / 2)), _box((w, 0.08, 0.1), (0, -d / 2 + 0.04, h + 0.05))]
    door = trimesh.creation.cylinder(radius=rng.uniform(0.15, 0.22), height=0.04, sections=24)
    door.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, (1, 0, 0)))
    parts.append(door.apply_translation((0, d / 2 + 0.02, h * 0.45)))
    return parts, h, np.array([w, d])


def primitive_clutter(rng: np.random.Generator) -> trimesh.Trimesh:
    """A cup, bottle, book, ball, box or bowl-like object, resting on z = 0."""
    kind = rng.choice(["cylinder", "box", "sphere", "cone", "capsule"])
    if kind == "cylinder":
        m = trimesh.creation.cylinder(radius=rng.uniform(0.03, 0.1), height=rng.uniform(0.06, 0.35), sections=16)
    elif kind == "box":
        m = trimesh.creation.box(extents=rng.uniform([0.05, 0.05, 0.02], [0.4, 0.3, 0.3]))
    elif kind == "sphere":
        m = trimesh.creation.icosphere(subdivisions=2, radius=rng.uniform(0.04, 0.15))
    elif kind == "cone":
        m = trimesh.creation.cone(radius=rng.uniform(0.04, 0.12), height=rng.uniform(0.08, 0.3), sections=16)
    else:
        m = trimesh.creation.capsule(height=rng.uniform(0.05, 0.25), radius=rng.uniform(0.02, 0.06))
    return m


def mesh_clutter(rng: np.random.Generator, unit_meshes: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    """One of ``unit_meshes`` at a real size (longest side in CLUTTER_SIZE), randomly oriented."""
    m = unit_meshes[int(rng.integers(len(unit_meshes)))].copy()
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=int(rng.integers(2**31))).as_matrix()
    m.apply_transform(T)
    m.apply_scale(rng.uniform(*CLUTTER_SIZE) / float(np.ptp(m.vertices, axis=0).max()))
    return m


def _rest_on(m: trimesh.Trimesh, x: float, y: float, z: float, yaw: float) -> trimesh.Trimesh:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", yaw).as_matrix()
    m = m.apply_transform(T)
    lo = m.bounds[0]
    ctr = m.bounds.mean(axis=0)
    return m.apply_translation((x - ctr[0], y - ctr[1], z - lo[2]))


#: Pieces that stand against a wall and carry clutter on their tops: piece -> builder (parts, top height, extents).
_AGAINST_A_WALL = {"cabinet": cabinet, "bed": bed, "desk": desk, "bookshelf": bookshelf, "appliance": appliance}


def make_room(rng: np.random.Generator, unit_meshes: list[trimesh.Trimesh] | None = None,
              furniture: tuple[int, int] = FURNITURE_COUNT, clutter: tuple[int, int] = CLUTTER_COUNT,
              kind: str = "mixed") -> Room:
    """A random room.

    Args:
        rng: the only source of randomness.
        unit_meshes: object meshes normalised to the unit sphere, used for clutter with primitives.
        furniture / clutter: inclusive ranges of the number of pieces.
        kind: one of :data:`ROOM_KINDS`, the furniture's mix (``"mixed"``: the shipped generator's).

    Returns:
        Room with floor, four walls (one or two doorways), an optional ceiling, furniture against
        the walls or free-standing, and clutter on the tops and on the floor.
    """
    mix = ROOM_KINDS[kind]
    W, D = rng.uniform(*ROOM_SIZE, 2)
    H = rng.uniform(*ROOM_HEIGHT)
    t = WALL_THICKNESS
    parts = [_box((W + 2 * t, D + 2 * t, t), (0, 0, -t / 2))]
    if rng.random() < 0.5:
        parts.append(_box((W + 2 * t, D + 2 * t, t), (0, 0, H + t / 2)))
    door_walls = set(rng.choice(4, size=int(rng.integers(1, 3)), replace=False).tolist())
    # walls: (length, centre, yaw); the wall's local +y faces the room
    walls = [(W, (0, -D / 2 - t / 2), 0.0), (W, (0, D / 2 + t / 2), np.pi),
             (D, (-W / 2 - t / 2, 0), -np.pi / 2), (D, (W / 2 + t / 2, 0), np.pi / 2)]
    for k, (length, c, yaw) in enumerate(walls):
        doors = []
        if k in door_walls:
            w = rng.uniform(*DOOR_WIDTH)
            doors.append((rng.uniform(-length / 2 + w / 2 + 0.2, length / 2 - w / 2 - 0.2), w, rng.uniform(*DOOR_HEIGHT)))
        parts += _place(wall_with_doors(length + 2 * t, H, doors), c, yaw)
    tops: list[tuple[np.ndarray, float, np.ndarray, float]] = []  # (centre xy, height, extents, yaw)
    for _ in range(int(rng.integers(furniture[0], furniture[1] + 1))):
        piece = rng.choice(list(mix), p=list(mix.values()))
        k = int(rng.integers(4))
        length, c, yaw = walls[k]
        along = rng.uniform(-0.35, 0.35) * length
        wall_dir = np.array([np.cos(yaw), np.sin(yaw)])
        inward = np.array([-np.sin(yaw), np.cos(yaw)])
        base = np.asarray(c) + along * wall_dir
        if piece == "table":
            p, h, ext = table(rng)
            free = rng.random() < 0.6
            yaw_f = rng.uniform(0, np.pi) if free else yaw
            xy = rng.uniform(-0.25, 0.25, 2) * (W, D) if free else base + inward * (ext[1] / 2 + t / 2 + 0.02)
            parts += _place(p, xy, yaw_f)
            tops.append((xy, h, ext, yaw_f))
            if rng.random() < 0.7:
                parts += _place(chair(rng), xy + rng.uniform(-0.5, 0.5, 2), rng.uniform(0, 2 * np.pi))
        elif piece == "chair":
            parts += _place(chair(rng), rng.uniform(-0.35, 0.35, 2) * (W, D), rng.uniform(0, 2 * np.pi))
        elif piece in _AGAINST_A_WALL:
            p, h, ext = _AGAINST_A_WALL[piece](rng)
            xy = base + inward * (ext[1] / 2 + t / 2 + 0.01)
            parts += _place(p, xy, yaw)
            tops.append((xy, h, ext, yaw))
        elif piece == "sofa":
            p = sofa(rng)
            parts += _place(p, base + inward * (0.6 + t / 2), yaw)
        else:
            p, h, ext = counter(rng, rng.uniform(1.0, 0.8 * length))
            xy = base + inward * (ext[1] / 2 + t / 2)
            parts += _place(p, xy, yaw)
            tops.append((xy, h, ext, yaw))
    for _ in range(int(rng.integers(clutter[0], clutter[1] + 1))):
        use_mesh = unit_meshes and rng.random() < 0.5
        m = mesh_clutter(rng, unit_meshes) if use_mesh else primitive_clutter(rng)
        if tops and rng.random() < 0.75:
            xy, h, ext, yaw = tops[int(rng.integers(len(tops)))]
            local = rng.uniform(-0.4, 0.4, 2) * ext
            R = Rotation.from_euler("z", yaw).as_matrix()[:2, :2]
            x, y = np.asarray(xy) + R @ local
            z = h
        else:
            x, y = rng.uniform(-0.45, 0.45, 2) * (W, D)
            z = 0.0
        parts.append(_rest_on(m, x, y, z, rng.uniform(0, 2 * np.pi)))
    mesh = trimesh.util.concatenate(parts)
    return Room(mesh=mesh, size=np.array([W, D, H]))
