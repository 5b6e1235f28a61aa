"""Stage-1 raw material: a corner seen by two random depth cameras, back-projected and voxel-subsampled.

Paper, Sec. 4.2 and supplementary: a corner where 3 to 10 faces of a primitive meet is rendered
to depth maps from a pair of cameras at random poses looking at it; each depth map is
back-projected to points and voxel-subsampled. The keypoint label of a view is the sampled point
closest to the true corner (the *apex*); the score target comes from the mesh
(:func:`~graphite_train.corners.labels.corner_score`). Cutting patches, building graphs and
per-node targets is done in :mod:`graphite_train.stage1`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .labels import apex_label
from .render import NEAR, MeshCaster, backproject, look_at, make_intrinsics, pixel_rays
from .shapes import Corner, make_corner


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


def voxel_subsample(points: np.ndarray, voxel_size: float, offset=None) -> np.ndarray:
    """Keep one real sample per occupied voxel: the one closest to the voxel's centroid.

    Distances equal to 1e-9 voxel count as ties and go to the lowest index, so the choice does
    not depend on float rounding (two points of a voxel are always equally far from its centroid).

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
    dist = np.round(np.linalg.norm(points - centroid[inverse], axis=1) / voxel_size, 9)
    order = np.lexsort((np.arange(len(points)), dist, inverse))
    first = np.ones(len(order), dtype=bool)
    first[1:] = inverse[order][1:] != inverse[order][:-1]
    return np.sort(order[first])


def _sample_direction(rng: np.random.Generator, axis: np.ndarray, half_angle: float) -> np.ndarray:
    cos_b = rng.uniform(np.cos(half_angle), 1.0)
    sin_b = np.sqrt(max(0.0, 1.0 - cos_b**2))
    phi = rng.uniform(0, 2 * np.pi)
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(axis, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    return cos_b * axis + sin_b * (np.cos(phi) * e1 + np.sin(phi) * e2)


def _try_view(corner: Corner, caster: MeshCaster, rng: np.random.Generator, K: np.ndarray, width: int,
              height: int, half_angle: float, distance_range, max_backface: float, apex_tol: float):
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
    if not caster.visible(cam[:3, 3], corner.apex):
        return None
    depth, face = caster.depth_and_faces(cam, K, width, height)
    hit = face >= 0
    if hit.sum() < 50:
        return None
    rays_world = pixel_rays(K, width, height).reshape(height, width, 3) @ cam[:3, :3].T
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
        depth[depth <= NEAR] = np.inf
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
    caster = MeshCaster(corner.mesh)
    views = []
    for _ in range(2):
        half = np.deg2rad(cone_half_angle_deg)
        view = None
        for attempt in range(max_tries):
            if attempt and attempt % 10 == 0:
                half *= 0.6
            view = _try_view(corner, caster, rng, K, width, height, half, distance_range, max_backface,
                             voxel_size if apex_tol is None else apex_tol)
            if view is not None:
                break
        if view is None:
            raise RuntimeError(f"no valid camera pose found for a {corner.kind} corner")
        views.append(view)
    (cam1, *v1), (cam2, *v2) = views
    p1, n1 = _view_points(corner, rng, cam1, *v1, K, voxel_size, noise_sigma)
    p2, n2 = _view_points(corner, rng, cam2, *v2, K, voxel_size, noise_sigma)
    i1, i2 = apex_label(p1, corner.apex), apex_label(p2, corner.apex)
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
