"""Stage-1 synthetic training data: random primitive corners seen by two depth cameras.

Graphite is first trained on "synthetic primitive corners" (paper, Sec. 4.2 and the
supplementary material): a corner where 3 to 10 faces of a primitive (box, pyramid, cone,
...) meet is rendered to depth maps from a pair of cameras at random poses looking at the
corner; each depth map is back-projected to points and voxel-subsampled. The keypoint label
is the sampled point closest to the true corner (the *apex*) and the per-patch score target
``S`` follows the sharpness of the corner (``S ~ 0`` for a flat patch).

This module produces exactly that raw material (points, normals, apex, score). Cutting
patches around the apex, building graphs and per-node value targets is done elsewhere.

Conventions:
    * Units are arbitrary "scene units"; a corner covers a neighbourhood of about one unit
      around its apex (faces extend 0.7-1.3 units from it).
    * Cameras follow the OpenCV pinhole convention: in camera coordinates ``+x`` points
      right, ``+y`` down and ``+z`` forward (viewing direction). ``cam_to_world`` is the
      (4, 4) rigid transform taking camera coordinates to world coordinates.
    * Pixel ``(row v, column u)`` is the ray through image coordinates ``(u, v)``, i.e.
      pixel centres sit at integer coordinates; ``depth[v, u]`` is the *z-depth* (distance
      along the optical axis, not along the ray) of the nearest surface, ``np.inf`` where
      the ray hits nothing.

Only numpy and trimesh are used; everything is deterministic given a
``numpy.random.Generator``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

__all__ = [
    "CORNER_KINDS",
    "Corner",
    "CornerViews",
    "backproject",
    "box_corner",
    "cone_corner",
    "corner_score",
    "flat_patch",
    "generate_corner_views",
    "look_at",
    "make_corner",
    "make_intrinsics",
    "prism_corner",
    "pyramid_corner",
    "render_corner_pair",
    "render_depth",
    "render_depth_and_faces",
    "voxel_subsample",
]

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

# Score parameters (see corner_score).
_SCORE_OUTER_RADIUS = 0.3
_SCORE_INNER_RADIUS = 0.1
_SCORE_DEFICIT_SCALE = 1.0  # radians

_NEAR = 1e-6
_BARY_EPS = 1e-9
_CLIP_NEAR = 1e-4


# --------------------------------------------------------------------------------------
# Data containers
# --------------------------------------------------------------------------------------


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


@dataclass(frozen=True, eq=False)
class CornerViews:
    """Two back-projected, voxel-subsampled renderings of one corner (same world frame).

    Attributes:
        points1: (N1, 3) float64 points seen by camera 1, world units.
        normals1: (N1, 3) float64 unit normals of ``points1`` (face normal of the hit
            triangle, oriented towards camera 1).
        points2: (N2, 3) float64 points seen by camera 2.
        normals2: (N2, 3) float64 unit normals of ``points2`` (oriented towards camera 2).
        apex: (3,) float64 true corner position.
        score: Saliency target of the corner in [0, 1].
        apex_index1: Index into ``points1`` of the point closest to the apex (keypoint label).
        apex_index2: Index into ``points2`` of the point closest to the apex.
        cam1: (4, 4) cam_to_world of camera 1.
        cam2: (4, 4) cam_to_world of camera 2.
        K: (3, 3) intrinsics shared by both cameras (pixels).
        kind: Corner kind.
        num_faces: Number of faces meeting at the apex.
    """

    points1: np.ndarray
    normals1: np.ndarray
    points2: np.ndarray
    normals2: np.ndarray
    apex: np.ndarray
    score: float
    apex_index1: int
    apex_index2: int
    cam1: np.ndarray
    cam2: np.ndarray
    K: np.ndarray
    kind: str
    num_faces: int


# --------------------------------------------------------------------------------------
# Score
# --------------------------------------------------------------------------------------


def _deficit_within(mesh: trimesh.Trimesh, center: np.ndarray, radius: float) -> float:
    """Net angular deficit (integrated Gaussian curvature, radians) of the interior
    vertices of ``mesh`` closer than ``radius`` to ``center``."""
    defects = 2.0 * np.pi - np.bincount(
        mesh.faces.ravel(), weights=mesh.face_angles.ravel(), minlength=len(mesh.vertices)
    )
    boundary = np.zeros(len(mesh.vertices), dtype=bool)
    edges = mesh.edges_sorted
    _, inverse, counts = np.unique(edges, axis=0, return_inverse=True, return_counts=True)
    boundary[edges[counts[inverse.ravel()] == 1].ravel()] = True
    near = np.linalg.norm(mesh.vertices - center, axis=1) < radius
    return float(defects[near & ~boundary].sum())


def corner_score(mesh: trimesh.Trimesh, apex: np.ndarray) -> float:
    """Saliency target ``S`` of a corner, from the angular deficit around its apex.

    With ``D(r)`` the net angular deficit (discrete integrated Gaussian curvature,
    ``sum(2*pi - sum of incident face angles)`` over interior mesh vertices within distance
    ``r`` of the apex, radians)::

        S = (1 - exp(-|D(0.3)| / 1 rad)) * clip(|D(0.1)| / |D(0.3)|, 0, 1)

    The first factor grows with the taper/height of the corner: 0 for a plane, 0.79 for a
    box corner (deficit pi/2), 0.23 for a low 10-sided pyramid or cone of slope 0.3, -> 1
    for tall spikes (deficit -> 2 pi). Inner (concave) and saddle-like corners use the
    magnitude. The second factor is the fraction of that curvature concentrated within 0.1
    units (about two voxels) of the apex: 1 for a sharp corner, lower for a rounded tip;
    gently curved "flat" patches get ``S`` of about 1e-3.

    Args:
        mesh: Corner surface; vertices within 0.3 of ``apex`` must be interior vertices
            and the apex must be a mesh vertex.
        apex: (3,) apex position.

    Returns:
        Score in [0, 1].
    """
    apex = np.asarray(apex, dtype=np.float64)
    outer = abs(_deficit_within(mesh, apex, _SCORE_OUTER_RADIUS))
    inner = abs(_deficit_within(mesh, apex, _SCORE_INNER_RADIUS))
    if outer < 1e-12:
        return 0.0
    sharp = 1.0 - np.exp(-outer / _SCORE_DEFICIT_SCALE)
    concentration = min(max(inner / outer, 0.0), 1.0)
    return float(np.clip(sharp * concentration, 0.0, 1.0))


# --------------------------------------------------------------------------------------
# Geometry builders (canonical frame: apex at origin, visible side towards +z or `axis`)
# --------------------------------------------------------------------------------------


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


# --------------------------------------------------------------------------------------
# Random corners
# --------------------------------------------------------------------------------------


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


# --------------------------------------------------------------------------------------
# Rendering
# --------------------------------------------------------------------------------------


def make_intrinsics(width: int, height: int, fov_deg: float = 60.0) -> np.ndarray:
    """Pinhole intrinsics with square pixels and the principal point at the image centre.

    Args:
        width: Image width, pixels.
        height: Image height, pixels.
        fov_deg: Horizontal field of view, degrees.

    Returns:
        (3, 3) float64 ``K`` with ``cx = (width - 1) / 2``, ``cy = (height - 1) / 2``.
    """
    f = 0.5 * width / np.tan(0.5 * np.deg2rad(fov_deg))
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def look_at(eye, target, roll: float = 0.0) -> np.ndarray:
    """Camera pose at ``eye`` whose optical axis (+z) points at ``target``.

    Args:
        eye: (3,) camera centre, world units.
        target: (3,) point imaged at the principal point.
        roll: Rotation about the optical axis, radians.

    Returns:
        (4, 4) float64 cam_to_world (OpenCV axes).
    """
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    helper = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = np.cos(roll), np.sin(roll)
    x, y = c * x + s * y, -s * x + c * y
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


def _pixel_rays(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H*W, 3) camera-frame ray directions with z = 1, row-major pixel order."""
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    pix = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], axis=0)
    d = np.linalg.solve(K, pix).T
    return d / d[:, 2:3]


def _ray_triangles(origin: np.ndarray, dirs: np.ndarray, tris: np.ndarray):
    """Moller-Trumbore, all rays x all triangles (edge-inclusive). Returns t (R, T), inf=miss."""
    e1 = tris[:, 1] - tris[:, 0]
    e2 = tris[:, 2] - tris[:, 0]
    p = np.cross(dirs[:, None, :], e2[None])  # (R, T, 3)
    det = np.einsum("rtk,tk->rt", p, e1)
    ok = np.abs(det) > 1e-14
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = origin[None, :] - tris[:, 0]  # (T, 3)
    u = np.einsum("rtk,tk->rt", p, s) * inv
    q = np.cross(s, e1)  # (T, 3)
    v = (dirs @ q.T) * inv
    t = (q * e2).sum(1)[None, :] * inv
    hit = ok & (u >= -_BARY_EPS) & (v >= -_BARY_EPS) & (u + v <= 1 + _BARY_EPS) & (t > _NEAR)
    return np.where(hit, t, np.inf)


def _clip_near(tri: np.ndarray, near: float) -> tuple[np.ndarray, np.ndarray]:
    """Clip camera-frame triangles (F, 3, 3) against the plane ``z = near``.

    Returns the clipped triangles (G, 3, 3) (0, 1 or 2 per input) and, for each, the index
    of the input triangle it came from.
    """
    front = tri[:, :, 2] >= near
    n_front = front.sum(1)
    out, owner = [tri[n_front == 3]], [np.flatnonzero(n_front == 3)]

    def cut(p, q):  # point on segment p->q at z = near
        t = (near - p[:, 2]) / (q[:, 2] - p[:, 2])
        return p + t[:, None] * (q - p)

    idx = np.flatnonzero(n_front == 1)
    if len(idx):
        i = np.argmax(front[idx], axis=1)
        a = tri[idx, i]
        b = tri[idx, (i + 1) % 3]
        c = tri[idx, (i + 2) % 3]
        out.append(np.stack([a, cut(a, b), cut(a, c)], axis=1))
        owner.append(idx)
    idx = np.flatnonzero(n_front == 2)
    if len(idx):
        j = np.argmin(front[idx], axis=1)
        c = tri[idx, j]
        a = tri[idx, (j + 1) % 3]
        b = tri[idx, (j + 2) % 3]
        pbc, pac = cut(b, c), cut(a, c)
        out += [np.stack([a, b, pbc], axis=1), np.stack([a, pbc, pac], axis=1)]
        owner += [idx, idx]
    return np.concatenate(out), np.concatenate(owner)


def render_depth_and_faces(mesh: trimesh.Trimesh, cam_to_world: np.ndarray, K: np.ndarray,
                           width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Z-buffer rasterisation of a triangle mesh with a pinhole camera.

    Triangles are clipped against a near plane (z = 1e-4), projected, the pixels inside
    each bounding box are tested with edge-inclusive barycentric coordinates, and the exact
    depth of the pixel ray / triangle plane intersection is kept when it is the nearest one
    (z-buffer). Results agree with exact nearest-hit ray casting.

    Args:
        mesh: Triangle mesh, world units.
        cam_to_world: (4, 4) camera pose (OpenCV axes).
        K: (3, 3) intrinsics, pixels.
        width: Image width W, pixels.
        height: Image height H, pixels.

    Returns:
        depth: (H, W) float64 z-depth, world units, ``np.inf`` where nothing is hit.
        face: (H, W) int64 index of the hit triangle, -1 where nothing is hit.
    """
    T = np.asarray(cam_to_world, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    R, t = T[:3, :3], T[:3, 3]
    verts = (np.asarray(mesh.vertices, dtype=np.float64) - t) @ R  # camera frame
    tf, fi = _clip_near(verts[np.asarray(mesh.faces)], _CLIP_NEAR)
    rays = _pixel_rays(K, width, height)
    depth = np.full(width * height, np.inf)
    face = np.full(width * height, -1, dtype=np.int64)
    if len(tf) == 0:
        return depth.reshape(height, width), face.reshape(height, width)

    proj = tf @ K.T
    uv = proj[:, :, :2] / proj[:, :, 2:3]  # (G, 3, 2) pixel coordinates
    lo = np.maximum(np.ceil(uv.min(axis=1) - 1e-9), 0)
    hi = np.minimum(np.floor(uv.max(axis=1) + 1e-9), [width - 1, height - 1])
    lo = np.where(np.isfinite(lo), lo, 0).astype(np.int64)
    hi = np.where(np.isfinite(hi), hi, -1).astype(np.int64)
    bw = np.maximum(hi[:, 0] - lo[:, 0] + 1, 0)
    bh = np.maximum(hi[:, 1] - lo[:, 1] + 1, 0)
    count = bw * bh
    M = np.stack([uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]], axis=2)  # columns: edges 1, 2
    det = M[:, 0, 0] * M[:, 1, 1] - M[:, 0, 1] * M[:, 1, 0]
    count[~(np.abs(det) > 1e-12)] = 0  # degenerate (edge-on) triangles cover no pixel
    total = int(count.sum())
    if total == 0:
        return depth.reshape(height, width), face.reshape(height, width)
    owner = np.repeat(np.arange(len(tf)), count)
    local = np.arange(total) - np.repeat(np.cumsum(count) - count, count)
    pu = lo[owner, 0] + local % bw[owner]
    pv = lo[owner, 1] + local // bw[owner]
    du = pu - uv[owner, 0, 0]
    dv = pv - uv[owner, 0, 1]
    d = det[owner]
    l1 = (M[owner, 1, 1] * du - M[owner, 0, 1] * dv) / d
    l2 = (-M[owner, 1, 0] * du + M[owner, 0, 0] * dv) / d
    inside = (l1 >= -_BARY_EPS) & (l2 >= -_BARY_EPS) & (l1 + l2 <= 1 + _BARY_EPS)
    owner, pix = owner[inside], (pv * width + pu)[inside]
    normal = np.cross(tf[:, 1] - tf[:, 0], tf[:, 2] - tf[:, 0])
    offset = (normal * tf[:, 0]).sum(1)
    with np.errstate(divide="ignore", invalid="ignore"):
        z = offset[owner] / (normal[owner] * rays[pix]).sum(1)  # rays have z = 1
    good = np.isfinite(z) & (z > _NEAR)
    cp, cd, cf = pix[good], z[good], fi[owner[good]]
    order = np.lexsort((cf, cd, cp))  # by pixel, then depth (ties: lower face id)
    cp, cd, cf = cp[order], cd[order], cf[order]
    first = np.ones(len(cp), dtype=bool)
    first[1:] = cp[1:] != cp[:-1]
    depth[cp[first]] = cd[first]
    face[cp[first]] = cf[first]
    return depth.reshape(height, width), face.reshape(height, width)


def render_depth(mesh: trimesh.Trimesh, cam_to_world: np.ndarray, K: np.ndarray,
                 width: int, height: int) -> np.ndarray:
    """Depth map of the nearest surface (z-buffer semantics).

    Args:
        mesh: Triangle mesh, world units.
        cam_to_world: (4, 4) camera pose (OpenCV axes: x right, y down, z forward).
        K: (3, 3) intrinsics, pixels.
        width: Image width W, pixels.
        height: Image height H, pixels.

    Returns:
        (H, W) float64 z-depth, world units, ``np.inf`` where no surface is hit.
    """
    return render_depth_and_faces(mesh, cam_to_world, K, width, height)[0]


def backproject(depth: np.ndarray, cam_to_world: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Back-project the finite pixels of a z-depth map to world points.

    Args:
        depth: (H, W) z-depth, world units; non-finite entries are skipped.
        cam_to_world: (4, 4) camera pose.
        K: (3, 3) intrinsics.

    Returns:
        (P, 3) float64 world points, in row-major order of the valid pixels.
    """
    depth = np.asarray(depth, dtype=np.float64)
    h, w = depth.shape
    valid = np.isfinite(depth).ravel()
    cam = _pixel_rays(np.asarray(K, dtype=np.float64), w, h)[valid] * depth.ravel()[valid, None]
    T = np.asarray(cam_to_world, dtype=np.float64)
    return cam @ T[:3, :3].T + T[:3, 3]


def voxel_subsample(points: np.ndarray, voxel_size: float, offset=None) -> np.ndarray:
    """Keep one real sample per occupied voxel: the one closest to the voxel's centroid.

    Args:
        points: (P, 3) points.
        voxel_size: Voxel edge length, units.
        offset: (3,) grid origin (default: the world origin).

    Returns:
        (Q,) int64 sorted indices into ``points`` of the kept samples.
    """
    points = np.asarray(points, dtype=np.float64)
    if len(points) == 0:
        return np.zeros(0, dtype=np.int64)
    off = np.zeros(3) if offset is None else np.asarray(offset, dtype=np.float64)
    keys = np.floor((points - off) / voxel_size).astype(np.int64)
    keys -= keys.min(axis=0)
    span = keys.max(axis=0) + 1
    flat = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]
    _, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)
    inverse = inverse.ravel()
    centroid = np.zeros((len(counts), 3))
    np.add.at(centroid, inverse, points)
    centroid /= counts[:, None]
    dist = np.linalg.norm(points - centroid[inverse], axis=1)
    order = np.lexsort((np.arange(len(points)), dist, inverse))
    first = np.ones(len(order), dtype=bool)
    first[1:] = inverse[order][1:] != inverse[order][:-1]
    return np.sort(order[first])


# --------------------------------------------------------------------------------------
# Camera pairs
# --------------------------------------------------------------------------------------


def _apex_visible(mesh: trimesh.Trimesh, eye: np.ndarray, apex: np.ndarray) -> bool:
    vec = apex - eye
    dist = np.linalg.norm(vec)
    t = _ray_triangles(eye, (vec / dist)[None], np.asarray(mesh.triangles))
    return bool(t.min() >= dist - 1e-4 * max(1.0, dist))


def _sample_direction(rng: np.random.Generator, axis: np.ndarray, half_angle: float) -> np.ndarray:
    cos_b = rng.uniform(np.cos(half_angle), 1.0)
    sin_b = np.sqrt(max(0.0, 1.0 - cos_b**2))
    phi = rng.uniform(0, 2 * np.pi)
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(axis, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    return cos_b * axis + sin_b * (np.cos(phi) * e1 + np.sin(phi) * e2)


def _try_view(corner: Corner, rng: np.random.Generator, K: np.ndarray, width: int, height: int,
              half_angle: float, distance_range, max_backface: float, apex_tol: float):
    """Sample one camera; return (cam, depth, face, backface mask) or None if rejected."""
    direction = _sample_direction(rng, corner.axis, half_angle)
    eye = corner.apex + rng.uniform(*distance_range) * direction
    jitter = rng.normal(0.0, 0.08, 3)
    jitter -= direction * np.dot(jitter, direction)
    cam = look_at(eye, corner.apex + jitter, roll=rng.uniform(0, 2 * np.pi))
    apex_cam = (corner.apex - cam[:3, 3]) @ cam[:3, :3]
    if apex_cam[2] <= 0:
        return None
    u, v = (K @ apex_cam)[:2] / apex_cam[2]
    margin = 0.15
    if not (margin * width <= u <= (1 - margin) * width
            and margin * height <= v <= (1 - margin) * height):
        return None
    if not _apex_visible(corner.mesh, cam[:3, 3], corner.apex):
        return None
    depth, face = render_depth_and_faces(corner.mesh, cam, K, width, height)
    hit = face >= 0
    if hit.sum() < 50:
        return None
    rays_world = _pixel_rays(K, width, height).reshape(height, width, 3) @ cam[:3, :3].T
    fn = np.asarray(corner.mesh.face_normals)
    back = np.zeros_like(hit)
    back[hit] = (fn[face[hit]] * rays_world[hit]).sum(1) > 0
    if back.sum() > max_backface * hit.sum():
        return None
    seen = np.where(back, np.inf, depth)
    if np.min(np.linalg.norm(backproject(seen, cam, K) - corner.apex, axis=1)) > apex_tol:
        return None  # apex visible only through a sliver: no sample lands near it
    return cam, depth, face, back


def _view_points(corner, rng, cam, depth, face, back, K, voxel_size, noise_sigma):
    depth = depth.copy()
    depth[back] = np.inf
    keep = np.isfinite(depth)
    if noise_sigma > 0:
        depth[keep] += rng.normal(0.0, noise_sigma, int(keep.sum()))
        depth[depth <= _NEAR] = np.inf
        keep = np.isfinite(depth)
    points = backproject(depth, cam, K)
    normals = np.asarray(corner.mesh.face_normals)[face[keep]]
    to_cam = cam[:3, 3] - points
    flip = (normals * to_cam).sum(1) < 0
    normals = np.where(flip[:, None], -normals, normals)
    idx = voxel_subsample(points, voxel_size, offset=rng.uniform(0.0, voxel_size, 3))
    return points[idx], normals[idx]


def render_corner_pair(corner: Corner, rng: np.random.Generator, voxel_size: float = 0.05,
                       noise_sigma: float = 0.0, *, width: int = 80, height: int = 80,
                       fov_deg: float = 60.0, distance_range: tuple[float, float] = (1.5, 3.0),
                       cone_half_angle_deg: float = 45.0, max_backface: float = 0.05,
                       apex_tol: float | None = None, max_tries: int = 60) -> CornerViews:
    """Render a corner from two random cameras looking at its apex and back-project.

    Each camera sits at distance ``U(distance_range)`` from the apex along a direction drawn
    uniformly from the cone of half-angle ``cone_half_angle_deg`` around ``corner.axis``,
    looks at the apex (plus a small jitter, random roll), and is rejected (resampled) when
    the apex falls outside the central 70 % of the image, is occluded, no rendered sample
    lies within ``apex_tol`` of it, fewer than 50 pixels hit, or more than ``max_backface``
    of the hits see a face from behind. The cone is
    narrowed after repeated rejections. Back-facing hits are dropped, depth gets optional
    gaussian noise, and each view is voxel-subsampled on a randomly offset grid.

    Args:
        corner: Corner to render.
        rng: Random generator.
        voxel_size: Voxel edge for subsampling, units.
        noise_sigma: Std of gaussian noise added to the depth (along the optical axis), units.
        width: Image width, pixels.
        height: Image height, pixels.
        fov_deg: Horizontal field of view, degrees.
        distance_range: (min, max) camera-to-apex distance, units.
        cone_half_angle_deg: Half-angle of the cone of viewing directions, degrees.
        max_backface: Maximum fraction of back-facing hits for a pose to be accepted.
        apex_tol: Maximum distance from the apex to its nearest rendered (pre-voxel) sample,
            units; defaults to ``voxel_size``.
        max_tries: Pose attempts per camera before giving up.

    Returns:
        CornerViews with both point sets in the corner's (world) frame.

    Raises:
        RuntimeError: If no acceptable pose is found.
    """
    K = make_intrinsics(width, height, fov_deg)
    views = []
    for _ in range(2):
        half = np.deg2rad(cone_half_angle_deg)
        view = None
        for attempt in range(max_tries):
            if attempt and attempt % 10 == 0:
                half *= 0.6
            view = _try_view(corner, rng, K, width, height, half, distance_range, max_backface,
                             voxel_size if apex_tol is None else apex_tol)
            if view is not None:
                break
        if view is None:
            raise RuntimeError(f"no valid camera pose found for a {corner.kind} corner")
        views.append(view)
    (cam1, *v1), (cam2, *v2) = views
    p1, n1 = _view_points(corner, rng, cam1, *v1, K, voxel_size, noise_sigma)
    p2, n2 = _view_points(corner, rng, cam2, *v2, K, voxel_size, noise_sigma)
    i1 = int(np.argmin(np.linalg.norm(p1 - corner.apex, axis=1)))
    i2 = int(np.argmin(np.linalg.norm(p2 - corner.apex, axis=1)))
    return CornerViews(p1, n1, p2, n2, corner.apex.copy(), corner.score, i1, i2, cam1, cam2, K,
                       corner.kind, corner.num_faces)


def generate_corner_views(num: int, seed: int, voxel_size: float = 0.05,
                          noise_sigma: float = 0.0, kind: str | None = None,
                          **render_kwargs) -> list[CornerViews]:
    """Generate ``num`` random corners, each rendered from a camera pair.

    Sample ``i`` uses its own generator spawned from ``numpy.random.SeedSequence(seed)``,
    so it depends only on ``(seed, i)``: same seed gives identical arrays, and chunks of a
    dataset can be generated in parallel processes. A corner for which no acceptable camera
    pose is found is replaced by a new draw from the same generator.

    Args:
        num: Number of corner pairs.
        seed: Seed.
        voxel_size: Voxel edge for subsampling, units.
        noise_sigma: Depth noise std, units.
        kind: Force one corner kind (see :func:`make_corner`).
        **render_kwargs: Forwarded to :func:`render_corner_pair`.

    Returns:
        List of ``num`` CornerViews.
    """
    out = []
    for child in np.random.SeedSequence(seed).spawn(num):
        rng = np.random.default_rng(child)
        for _ in range(20):
            corner = make_corner(rng, kind)
            try:
                views = render_corner_pair(corner, rng, voxel_size, noise_sigma, **render_kwargs)
            except RuntimeError:
                continue
            break
        else:
            raise RuntimeError("could not render a corner pair with the given settings")
        out.append(views)
    return out
