"""The former hand-written z-buffer rasteriser, kept only to check RaycastingScene against it."""

from __future__ import annotations

import numpy as np
import trimesh

from .render import pixel_rays

_NEAR = 1e-6
_BARY_EPS = 1e-9
_CLIP_NEAR = 1e-4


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
    rays = pixel_rays(K, width, height)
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
