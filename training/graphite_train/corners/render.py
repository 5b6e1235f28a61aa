"""Pinhole cameras and depth rendering of triangle meshes with Open3D's RaycastingScene.

Conventions:
    * Cameras follow the OpenCV pinhole convention: in camera coordinates ``+x`` points right,
      ``+y`` down and ``+z`` forward (viewing direction). ``cam_to_world`` is the (4, 4) rigid
      transform taking camera coordinates to world coordinates.
    * Pixel ``(row v, column u)`` is the ray through image coordinates ``(u, v)``, i.e. pixel
      centres sit at integer coordinates; ``depth[v, u]`` is the *z-depth* (distance along the
      optical axis, not along the ray) of the nearest surface, ``np.inf`` where the ray hits nothing.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
import trimesh

#: Hits closer than this to the camera (z-depth, units) are ignored.
NEAR = 1e-6


class MeshCaster:
    """Nearest-hit ray casting against one triangle mesh (an Open3D RaycastingScene, built once).

    The scene (float32) decides which triangle a ray hits first; the hit distance is then
    recomputed in float64 from that triangle's plane, so rendered points lie on the mesh to
    float64 precision.

    Args:
        mesh: triangle mesh, world units.
    """

    def __init__(self, mesh: trimesh.Trimesh) -> None:
        self.vertices = np.asarray(mesh.vertices, dtype=np.float64)
        self.faces = np.asarray(mesh.faces, dtype=np.int64)
        self.face_normals = np.asarray(mesh.face_normals, dtype=np.float64)
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(o3d.core.Tensor(self.vertices.astype(np.float32)),
                                  o3d.core.Tensor(self.faces.astype(np.uint32)))

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """First hit of rays ``origins + t * directions`` with ``t > 0`` (directions need not be unit).

        Args:
            origins: (R, 3) ray origins, world units.
            directions: (R, 3) ray directions.

        Returns:
            t: (R,) float64 ray parameter of the hit (world distance / |direction|), ``np.inf`` on a miss.
            face: (R,) int64 index of the hit triangle, -1 on a miss.
        """
        origins = np.broadcast_to(np.asarray(origins, dtype=np.float64), directions.shape)
        rays = np.hstack([origins, directions]).astype(np.float32)
        ans = self._scene.cast_rays(o3d.core.Tensor(rays))
        hit = np.isfinite(ans["t_hit"].numpy())
        face = np.where(hit, ans["primitive_ids"].numpy().astype(np.int64), -1)
        t = np.full(len(rays), np.inf)
        f = face[hit]
        n = self.face_normals[f]
        with np.errstate(divide="ignore", invalid="ignore"):
            t_hit = ((self.vertices[self.faces[f, 0]] - origins[hit]) * n).sum(1) / (directions[hit] * n).sum(1)
        t[hit] = t_hit
        return t, face

    def depth_and_faces(self, cam_to_world: np.ndarray, K: np.ndarray, width: int,
                        height: int) -> tuple[np.ndarray, np.ndarray]:
        """Depth map and hit-triangle map seen by a pinhole camera.

        Args:
            cam_to_world: (4, 4) camera pose (OpenCV axes).
            K: (3, 3) intrinsics, pixels.
            width: image width W, pixels.
            height: image height H, pixels.

        Returns:
            depth: (H, W) float64 z-depth, world units, ``np.inf`` where nothing is hit.
            face: (H, W) int64 index of the hit triangle, -1 where nothing is hit.
        """
        T = np.asarray(cam_to_world, dtype=np.float64)
        dirs = pixel_rays(np.asarray(K, dtype=np.float64), width, height) @ T[:3, :3].T  # camera z = 1
        depth, face = self.cast(T[:3, 3], dirs)  # t along a z = 1 ray is the z-depth
        miss = ~(np.isfinite(depth) & (depth > NEAR))
        depth[miss], face[miss] = np.inf, -1
        return depth.reshape(height, width), face.reshape(height, width)

    def visible(self, eye: np.ndarray, point: np.ndarray) -> bool:
        """Whether ``point`` (on or off the mesh) is seen from ``eye`` with no surface in between."""
        vec = np.asarray(point, dtype=np.float64) - eye
        dist = np.linalg.norm(vec)
        t, _ = self.cast(np.asarray(eye, dtype=np.float64)[None], (vec / dist)[None])
        return bool(t[0] >= dist - 1e-4 * max(1.0, dist))


def render_depth_and_faces(mesh: trimesh.Trimesh, cam_to_world: np.ndarray, K: np.ndarray,
                           width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Depth map (H, W) and hit-triangle ids (H, W) of ``mesh``; see :meth:`MeshCaster.depth_and_faces`."""
    return MeshCaster(mesh).depth_and_faces(cam_to_world, K, width, height)


def render_depth(mesh: trimesh.Trimesh, cam_to_world: np.ndarray, K: np.ndarray,
                 width: int, height: int) -> np.ndarray:
    """(H, W) float64 z-depth of the nearest surface, world units, ``np.inf`` where nothing is hit."""
    return MeshCaster(mesh).depth_and_faces(cam_to_world, K, width, height)[0]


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


def pixel_rays(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H*W, 3) camera-frame ray directions with z = 1, row-major pixel order.

    ``K`` is a pinhole matrix ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` (skew ``s`` allowed).
    """
    (fx, s, cx), (_, fy, cy) = K[0], K[1]
    v, u = np.divmod(np.arange(width * height, dtype=np.float64), width)
    y = (v - cy) / fy
    return np.stack([(u - cx - s * y) / fx, y, np.ones_like(u)], axis=1)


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
    cam = pixel_rays(np.asarray(K, dtype=np.float64), w, h)[valid] * depth.ravel()[valid, None]
    T = np.asarray(cam_to_world, dtype=np.float64)
    return cam @ T[:3, :3].T + T[:3, 3]
