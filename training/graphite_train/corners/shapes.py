"""Mesh builders of synthetic primitive corners: boxes, pyramids, cones, prisms, flat patches.

Every builder returns a :class:`Corner` in a canonical frame (apex at the origin, visible side
towards ``axis``); :func:`make_corner` samples a random one and rotates it about its apex. Units
are arbitrary "scene units": a corner covers about one unit around its apex (faces extend 0.7-1.3
units). Meshes are ``trimesh.Trimesh`` with consistent winding (face normals point to the visible
side); everything is deterministic given a ``numpy.random.Generator``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from .labels import corner_score

#: Kinds produced by :func:`make_corner` and their sampling probabilities.
CORNER_KINDS: dict[str, float] = {
    "flat": 0.10,
    "box": 0.10,
    "box_inner": 0.06,
    "pyramid": 0.30,
    "curved_pyramid": 0.14,
    "cone": 0.10,
    "rounded_cone": 0.06,
    "prism": 0.14,
}


@dataclass(frozen=True, eq=False)
class Corner:
    """A synthetic primitive corner.

    Attributes:
        mesh: Surface around the apex (``trimesh.Trimesh``), about one unit in size. Face
            winding is consistent: ``mesh.face_normals`` point to the open (visible) side.
        apex: (3,) float64 position of the corner point (the keypoint), world units.
        num_faces: Number of surface pieces meeting at the apex (3-10 for boxes, pyramids
            and prisms; 1 for cones, which have a single curved face, and flat patches).
        kind: One of :data:`CORNER_KINDS`.
        score: Saliency target in [0, 1] computed by :func:`corner_score` (~0 when flat).
        axis: (3,) unit vector pointing from the apex to the side from which the corner is
            visible (angle-weighted mean of the face normals at the apex); cameras are
            placed in a cone around it.
    """

    mesh: trimesh.Trimesh
    apex: np.ndarray
    num_faces: int
    kind: str
    score: float
    axis: np.ndarray


def _polar_heightfield(
    height, breaks: np.ndarray, extent: float, slope=None, n_theta: int = 48, n_rings: int = 12
) -> trimesh.Trimesh:
    """Triangulate ``z = height(r, theta)`` over a star-shaped domain, apex at the origin.

    ``breaks`` are angles (radians, increasing, within [0, 2 pi)) that must be grid lines
    (face creases); sectors between them are subdivided to roughly ``n_theta`` steps in
    total. Along azimuth ``theta`` the domain reaches ``extent / sqrt(1 + slope(theta)^2)``
    so that the surface extends about ``extent`` from the apex even when it is steep
    (``slope`` defaults to 0). Ring radii are graded towards the apex. Triangles are wound
    counter-clockwise seen from +z, so face normals point up.
    """
    breaks = np.sort(np.mod(np.asarray(breaks, dtype=np.float64), 2 * np.pi))
    if len(breaks) == 0:
        breaks = np.array([0.0])
    ext = np.append(breaks, breaks[0] + 2 * np.pi)
    thetas = []
    for a, b in zip(ext[:-1], ext[1:]):
        m = max(1, int(np.ceil((b - a) / (2 * np.pi / n_theta))))
        thetas.append(a + (b - a) * np.arange(m) / m)
    theta = np.concatenate(thetas)
    rmax = extent / np.sqrt(1.0 + (0.0 if slope is None else slope(theta)) ** 2)
    rr, tt = np.meshgrid(np.arange(1, n_rings + 1) / n_rings, theta, indexing="ij")
    rr = rr**1.7 * rmax  # (n_rings, T)
    zz = height(rr, tt)
    ring_vertices = np.stack([rr * np.cos(tt), rr * np.sin(tt), zz], axis=-1).reshape(-1, 3)
    vertices = np.vstack([[0.0, 0.0, float(height(np.zeros(1), np.zeros(1))[0])], ring_vertices])
    n_t = len(theta)
    idx = 1 + np.arange(n_rings * n_t).reshape(n_rings, n_t)
    nxt = np.roll(idx, -1, axis=1)
    fan = np.stack([np.zeros(n_t, dtype=int), idx[0], nxt[0]], axis=1)
    a, b, c, d = idx[:-1], nxt[:-1], idx[1:], nxt[1:]
    quads1 = np.stack([a, c, d], axis=-1).reshape(-1, 3)
    quads2 = np.stack([a, d, b], axis=-1).reshape(-1, 3)
    faces = np.vstack([fan, quads1, quads2])
    return trimesh.Trimesh(vertices=vertices, faces=faces, process=False)


def _finish(mesh: trimesh.Trimesh, num_faces: int, kind: str, axis=(0.0, 0.0, 1.0)) -> Corner:
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    apex = np.zeros(3)
    return Corner(mesh, apex, int(num_faces), kind, corner_score(mesh, apex), axis)


def flat_patch(curvatures: tuple[float, float] = (0.0, 0.0), radius: float = 1.0,
               direction: float = 0.0) -> Corner:
    """A flat or gently curved (non-corner) patch ``z = k1 x'^2 + k2 y'^2``.

    Args:
        curvatures: (k1, k2) quadric coefficients, 1/units (|k| <~ 0.15 is "near flat").
        radius: Patch radius, units.
        direction: Angle (radians) of the principal direction ``x'`` in the xy plane.

    Returns:
        Corner of kind ``"flat"`` centred at the origin, ``num_faces`` 1.
    """
    k1, k2 = curvatures

    def height(r, t):
        return r**2 * (k1 * np.cos(t - direction) ** 2 + k2 * np.sin(t - direction) ** 2)

    mesh = _polar_heightfield(height, np.array([0.0]), radius)
    return _finish(mesh, 1, "flat")


def pyramid_corner(thetas, slopes, radius: float = 1.0, curvature: float = 0.0,
                   rounding: float = 0.0, inner: bool = False, kind: str | None = None) -> Corner:
    """Apex of a k-sided pyramid (planar faces unless curved/rounded).

    Edge ``i`` leaves the apex along azimuth ``thetas[i]`` descending with slope
    ``slopes[i]`` (drop per unit horizontal distance); face ``i`` is the plane through the
    apex and edges ``i`` and ``i+1``. The surface is
    ``z = sign * (rho(r) * (a_i cos t + b_i sin t)) + curvature * r^2`` in sector ``i``,
    with ``rho(r) = sqrt(r^2 + rounding^2) - rounding`` (``= r`` when sharp) and
    ``sign = -1`` for an inner (concave) corner.

    Args:
        thetas: (k,) edge azimuths, radians; consecutive gaps must be below pi.
        slopes: (k,) positive edge slopes.
        radius: Distance the faces extend from the apex, units (the horizontal reach
            along an azimuth of slope ``s`` is ``radius / sqrt(1 + s^2)``).
        curvature: Coefficient of the ``r^2`` term bending all faces, 1/units.
        rounding: Tip rounding radius, units.
        inner: Concave (dimple) instead of convex (spike) corner.
        kind: Kind label; defaults to ``"pyramid"``.

    Returns:
        Corner with ``num_faces == k``.
    """
    thetas = np.mod(np.asarray(thetas, dtype=np.float64), 2 * np.pi)
    order = np.argsort(thetas)
    thetas = thetas[order]
    slopes = np.asarray(slopes, dtype=np.float64)[order]
    k = len(thetas)
    if k < 3:
        raise ValueError("a pyramid corner needs at least 3 faces")
    gaps = np.diff(np.append(thetas, thetas[0] + 2 * np.pi))
    if np.any(gaps >= np.pi - 1e-6):
        raise ValueError("consecutive edge azimuths must be less than pi apart")
    coef = np.empty((k, 2))
    for i in range(k):
        j = (i + 1) % k
        A = np.array([[np.cos(thetas[i]), np.sin(thetas[i])],
                      [np.cos(thetas[j]), np.sin(thetas[j])]])
        coef[i] = np.linalg.solve(A, -np.array([slopes[i], slopes[j]]))
    sign = -1.0 if inner else 1.0

    def lin(t):
        t = np.mod(t, 2 * np.pi)
        sector = (np.searchsorted(thetas, t + 1e-12, side="right") - 1) % k
        return coef[sector, 0] * np.cos(t) + coef[sector, 1] * np.sin(t)

    def height(r, t):
        rho = np.sqrt(r**2 + rounding**2) - rounding
        return sign * rho * lin(t) + curvature * r**2

    mesh = _polar_heightfield(height, thetas, radius, slope=lin)
    return _finish(mesh, k, kind or "pyramid")


def cone_corner(slope: float, radius: float = 1.0, eccentricity: float = 0.0,
                direction: float = 0.0, rounding: float = 0.0, inner: bool = False,
                n_facets: int = 64) -> Corner:
    """Tip of a (possibly elliptic, rounded or inverted) cone, finely faceted.

    Surface: ``z = -sign * s(t) * (sqrt(r^2 + rounding^2) - rounding)`` with
    ``s(t) = slope * (1 + eccentricity * cos(2 (t - direction)))``.

    Args:
        slope: Mean slope of the cone's rulings (1 / tan(half opening angle)).
        radius: Distance the surface extends from the apex along the rulings, units.
        eccentricity: In [0, 1), elliptic deformation.
        direction: Azimuth of the steepest ruling, radians.
        rounding: Tip rounding radius, units (kind becomes ``"rounded_cone"`` if > 0).
        inner: Concave (funnel) instead of convex cone.
        n_facets: Number of angular facets.

    Returns:
        Corner with ``num_faces == 1`` (one smooth curved face).
    """
    sign = -1.0 if inner else 1.0

    def ruling_slope(t):
        return slope * (1.0 + eccentricity * np.cos(2.0 * (t - direction)))

    def height(r, t):
        return -sign * ruling_slope(t) * (np.sqrt(r**2 + rounding**2) - rounding)

    mesh = _polar_heightfield(height, np.array([0.0]), radius, slope=ruling_slope,
                              n_theta=n_facets)
    return _finish(mesh, 1, "rounded_cone" if rounding > 0 else "cone")


def box_corner(extents=(1.0, 1.0, 1.0), inner: bool = False) -> Corner:
    """Corner of an axis-aligned box: three orthogonal rectangles meeting at the origin.

    Outer corner: faces ``x=0, y=0, z=0`` of the box ``[-a,0]x[-b,0]x[-c,0]``; inner
    (room-corner) variant: faces of ``[0,a]x[0,b]x[0,c]`` seen from inside. In both cases
    the visible side is towards ``(1, 1, 1)`` and face normals are ``+x, +y, +z``.

    Args:
        extents: (a, b, c) side lengths, units.
        inner: Concave room corner instead of convex box corner.

    Returns:
        Corner of kind ``"box"`` or ``"box_inner"``, ``num_faces`` 3 (deficit pi/2).
    """
    a, b, c = (float(e) for e in extents)
    s = 1.0 if inner else -1.0
    vertices = np.array([
        [0, 0, 0],
        [s * a, 0, 0], [0, s * b, 0], [0, 0, s * c],
        [0, s * b, s * c], [s * a, 0, s * c], [s * a, s * b, 0],
    ], dtype=np.float64)
    # quads: x=0: (0, 2, 4, 3); y=0: (0, 3, 5, 1); z=0: (0, 1, 6, 2)
    quads = [(0, 2, 4, 3), (0, 3, 5, 1), (0, 1, 6, 2)]
    normals = np.eye(3)
    faces = []
    for (i, j, k, m), n in zip(quads, normals):
        for tri in ((i, j, k), (i, k, m)):
            v = vertices[list(tri)]
            if np.dot(np.cross(v[1] - v[0], v[2] - v[0]), n) < 0:
                tri = tri[::-1]
            faces.append(tri)
    mesh = trimesh.Trimesh(vertices=vertices, faces=np.array(faces), process=False)
    return _finish(mesh, 3, "box_inner" if inner else "box", axis=(1.0, 1.0, 1.0))


def prism_corner(angle: float, height: float = 1.0, radius: float = 1.0) -> Corner:
    """Top corner of an extruded polygon: a planar top face with interior angle ``angle``
    and two vertical walls going down by ``height``.

    ``angle < pi`` gives a convex prism corner, ``angle > pi`` the top of a re-entrant
    (L-shaped) notch, a saddle-like corner with negative deficit ``pi - angle``.

    Args:
        angle: Interior angle of the polygon at the corner, radians in (0, 2 pi).
        height: Wall height, units.
        radius: Extent of the top face and wall width, units.

    Returns:
        Corner of kind ``"prism"``, ``num_faces`` 3.
    """
    n_arc = max(2, int(np.ceil(angle / (2 * np.pi / 48))))
    t = np.linspace(0.0, angle, n_arc + 1)
    arc = np.stack([radius * np.cos(t), radius * np.sin(t), np.zeros_like(t)], axis=1)
    bottom = np.array([[0.0, 0.0, -height]])
    a_low = arc[0] + [0.0, 0.0, -height]
    b_low = arc[-1] + [0.0, 0.0, -height]
    vertices = np.vstack([[[0.0, 0.0, 0.0]], arc, bottom, [a_low], [b_low]])
    n = len(vertices)
    i_bottom, i_alow, i_blow = n - 3, n - 2, n - 1
    i_a, i_b = 1, n_arc + 1
    top = [(0, 1 + i, 2 + i) for i in range(n_arc)]  # CCW from +z
    # wall 1 (along azimuth 0), outward normal -y: order chosen to face -y
    wall1 = [(0, i_bottom, i_alow), (0, i_alow, i_a)]
    # wall 2 (along azimuth angle), outward normal (sin, -cos, 0) rotated: faces away from solid
    wall2 = [(0, i_b, i_blow), (0, i_blow, i_bottom)]
    mesh = trimesh.Trimesh(vertices=vertices, faces=np.array(top + wall1 + wall2), process=False)
    # orient walls consistently with outward normals
    n1 = np.array([0.0, -1.0, 0.0])
    n2 = np.array([-np.sin(angle), np.cos(angle), 0.0])
    faces = mesh.faces.copy()
    fn = mesh.face_normals
    for fi in range(len(top), len(faces)):
        want = n1 if fi < len(top) + 2 else n2
        if np.dot(fn[fi], want) < 0:
            faces[fi] = faces[fi][::-1]
    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=False)
    axis = angle * np.array([0.0, 0.0, 1.0]) + 0.5 * np.pi * (n1 + n2)
    return _finish(mesh, 3, "prism", axis=axis)


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def _random_pyramid_params(rng: np.random.Generator, k: int):
    spacing = 2 * np.pi / k
    thetas = rng.uniform(0, 2 * np.pi) + spacing * (np.arange(k) + rng.uniform(-0.2, 0.2, k))
    base = np.exp(rng.uniform(np.log(0.35), np.log(3.0)))
    slopes = base * np.exp(rng.normal(0.0, 0.3, k))
    return thetas, slopes


def _sample_canonical(rng: np.random.Generator, kind: str) -> Corner:
    radius = rng.uniform(0.9, 1.3)
    if kind == "flat":
        if rng.random() < 0.4:
            curv = (0.0, 0.0)
        else:
            curv = tuple(rng.uniform(-0.15, 0.15, 2))
        return flat_patch(curv, radius, rng.uniform(0, np.pi))
    if kind in ("box", "box_inner"):
        return box_corner(rng.uniform(0.7, 1.3, 3), inner=kind == "box_inner")
    if kind == "pyramid":
        k = int(rng.integers(3, 11))
        thetas, slopes = _random_pyramid_params(rng, k)
        return pyramid_corner(thetas, slopes, radius, inner=rng.random() < 0.25)
    if kind == "curved_pyramid":
        k = int(rng.integers(3, 11))
        thetas, slopes = _random_pyramid_params(rng, k)
        curvature = rng.uniform(-0.5, 0.5)
        rounding = rng.uniform(0.0, 0.15) if rng.random() < 0.5 else 0.0
        return pyramid_corner(thetas, slopes, radius, curvature=curvature, rounding=rounding,
                              inner=rng.random() < 0.25, kind="curved_pyramid")
    if kind in ("cone", "rounded_cone"):
        slope = np.exp(rng.uniform(np.log(0.3), np.log(3.0)))
        rounding = rng.uniform(0.03, 0.25) if kind == "rounded_cone" else 0.0
        return cone_corner(slope, radius, eccentricity=rng.uniform(0.0, 0.4),
                           direction=rng.uniform(0, np.pi), rounding=rounding,
                           inner=rng.random() < 0.25)
    if kind == "prism":
        if rng.random() < 0.7:
            angle = np.deg2rad(rng.uniform(45.0, 160.0))
        else:
            angle = np.deg2rad(rng.uniform(200.0, 300.0))
        return prism_corner(angle, rng.uniform(0.5, 1.2), radius)
    raise ValueError(f"unknown corner kind {kind!r}; expected one of {sorted(CORNER_KINDS)}")


def make_corner(rng: np.random.Generator, kind: str | None = None) -> Corner:
    """Sample a random primitive corner (or flat patch), randomly rotated about its apex.

    Kinds (probabilities in :data:`CORNER_KINDS`): ``flat`` (plane or gently curved
    quadric, score ~0), ``box`` / ``box_inner`` (convex / room corner of a cuboid, 3 faces),
    ``pyramid`` (k = 3..10 planar faces with jittered azimuths and per-edge slopes 0.2-5,
    convex or concave), ``curved_pyramid`` (same with bent faces and optionally a rounded
    tip), ``cone`` / ``rounded_cone`` (elliptic cones, 64 facets, sharp or rounded tip,
    convex or funnel) and ``prism`` (extruded polygon corner, convex or re-entrant).

    Args:
        rng: Random generator (the only source of randomness).
        kind: Force a kind; sampled from :data:`CORNER_KINDS` when ``None``.

    Returns:
        Corner with its apex at the origin.
    """
    if kind is None:
        names = list(CORNER_KINDS)
        p = np.array([CORNER_KINDS[n] for n in names])
        kind = names[int(rng.choice(len(names), p=p / p.sum()))]
    canonical = _sample_canonical(rng, kind)
    R = _random_rotation(rng)
    mesh = trimesh.Trimesh(vertices=canonical.mesh.vertices @ R.T, faces=canonical.mesh.faces,
                           process=False)
    return Corner(mesh, canonical.apex.copy(), canonical.num_faces, canonical.kind,
                  canonical.score, R @ canonical.axis)
