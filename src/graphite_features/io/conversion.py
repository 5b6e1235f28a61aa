"""The single place where user point-cloud objects become numpy arrays (and back).

Accepted everywhere a cloud is taken: ``open3d.geometry.PointCloud``,
``open3d.t.geometry.PointCloud``, numpy arrays or torch tensors of shape (N, 3) or (N, 6)
(xyz + unit normals), :class:`PointSet` (points with normals of any length), ``trimesh.Trimesh``
(sampled on its surface), ``trimesh.PointCloud`` and file paths (.ply, .pcd, .xyz, .xyzn,
.xyzrgb, .pts, .npy; a .ply with faces, .obj, .stl and .off are meshes, sampled on their
surface like a ``trimesh.Trimesh``). Every function returns fresh copies: the caller's object
is never modified.
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import open3d as o3d

from ..errors import InvalidArgumentError, InvalidPointCloudError

#: Points sampled on a mesh (``trimesh.Trimesh`` or mesh file) given as a cloud (seeded, so repeatable).
MESH_SAMPLE_COUNT = 20_000
#: File suffixes that always hold a triangle mesh (read with trimesh).
MESH_SUFFIXES = (".obj", ".stl", ".off")
#: File suffixes read by :mod:`graphite_features.io.readers` (optional libraries: the ``las`` and ``e57`` extras).
SURVEY_SUFFIXES = (".las", ".laz", ".e57")
#: File suffixes read by :func:`read_point_cloud` (a .ply holds a cloud or a mesh).
SUPPORTED_SUFFIXES = (".ply", ".pcd", ".xyz", ".xyzn", ".xyzrgb", ".pts", ".npy", *MESH_SUFFIXES, *SURVEY_SUFFIXES)
#: The last three columns of an (N, 6) array are normals only if every row has length 1 within this.
NORMAL_LENGTH_TOLERANCE = 0.01


@dataclass(frozen=True)
class PointSet:
    """A cloud: ``points`` (N, 3), optional ``normals`` (N, 3) and optional sensor ``viewpoint`` (3,).

    Returned by :func:`read_point_cloud` (float64, unit normals) and accepted wherever a cloud is
    taken. Build one to pass normals explicitly, e.g. ``PointSet(xyz, normals)``: normals of any
    non-zero length are accepted there and normalised. ``viewpoint`` is where the sensor was, in
    the cloud's coordinates (a PCD file's ``VIEWPOINT`` header, an E57 scan's pose); models that
    expect a sensor position use it when the caller gives none.
    """

    points: np.ndarray
    normals: np.ndarray | None = None
    viewpoint: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.points)


def as_point_set(data, *, name: str = "pcd", min_points: int = 1, require_normals: bool = False) -> PointSet:
    """Convert any supported cloud to a validated :class:`PointSet` (copies, never views).

    Args:
        data: the cloud (see module docstring for accepted types).
        name: argument name used in error messages.
        min_points: fewest points accepted.
        require_normals: raise if the cloud carries no normals.

    Returns:
        PointSet with ``points`` (N, 3) float64 C-contiguous and ``normals`` (N, 3) float64 of unit
        length, or None when the input has none.

    Raises:
        InvalidPointCloudError: unsupported type, wrong shape or dtype, fewer than ``min_points``
            points, NaN/inf in points or normals, zero-length normals, unreadable file.
    """
    points, normals, viewpoint = _extract_arrays(data, name)
    points = _clean_array(points, f"{name} points")
    if len(points) < min_points:
        raise InvalidPointCloudError(
            f"{name} must have at least {min_points} points, got {len(points)}"
            + (" (the cloud is empty)" if len(points) == 0 else "")
        )
    if normals is not None:
        normals = _clean_array(normals, f"{name} normals")
        if normals.shape != points.shape:
            raise InvalidPointCloudError(f"{name} normals must be {points.shape}, got {normals.shape}")
        lengths = np.linalg.norm(normals, axis=1)
        bad = int(np.count_nonzero(lengths < 1e-12))
        if bad:
            raise InvalidPointCloudError(
                f"{name} has {bad} zero-length normals; drop the normals (they are then estimated) or fix them"
            )
        normals = normals / lengths[:, None]
    elif require_normals:
        raise InvalidPointCloudError(f"{name} has no normals")
    if viewpoint is not None:
        viewpoint = _clean_array(np.asarray(viewpoint, dtype=np.float64).reshape(1, -1), f"{name} viewpoint")
        if viewpoint.shape != (1, 3):
            raise InvalidPointCloudError(f"{name} viewpoint must be 3 numbers, got {viewpoint.size}")
        viewpoint = viewpoint[0]
    return PointSet(points=points, normals=normals, viewpoint=viewpoint)


def _extract_arrays(data, name: str) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Return (points, normals-or-None, viewpoint-or-None) as raw arrays of whatever dtype the input had."""
    if isinstance(data, PointSet):
        return data.points, data.normals, data.viewpoint
    if isinstance(data, (str, os.PathLike)):
        ps = _read_raw(Path(data))
        return ps.points, ps.normals, ps.viewpoint
    if isinstance(data, o3d.geometry.PointCloud):
        pts = np.asarray(data.points)
        return pts, (np.asarray(data.normals) if data.has_normals() else None), None
    if isinstance(data, o3d.t.geometry.PointCloud):
        pts = data.point.positions.cpu().numpy() if "positions" in data.point else np.zeros((0, 3))
        nrm = data.point.normals.cpu().numpy() if "normals" in data.point else None
        return pts, nrm, None
    # A trimesh object exists only once trimesh is imported; importing it here for every array would
    # cost each process's first call about 0.5 s (trimesh pulls in networkx and scipy.optimize).
    trimesh = sys.modules.get("trimesh")
    if trimesh is not None and isinstance(data, trimesh.Trimesh):
        ps = sample_mesh_surface(data, name)
        return ps.points, ps.normals, None
    if trimesh is not None and isinstance(data, trimesh.PointCloud):
        return np.asarray(data.vertices), None, None
    if type(data).__module__.startswith("torch"):
        data = data.detach().cpu().numpy()
    if isinstance(data, np.ndarray):
        return (*split_columns(data, name), None)
    raise InvalidPointCloudError(
        f"{name} must be an open3d PointCloud, an (N, 3)/(N, 6) array, a trimesh object or a file path, "
        f"got {type(data).__name__}"
    )


def split_columns(arr: np.ndarray, what: str) -> tuple[np.ndarray, np.ndarray | None]:
    """Split an (N, 3) or (N, 6) array into points (N, 3) and normals (N, 3) or None (views).

    Raises:
        InvalidPointCloudError: another shape, or an (N, 6) array whose last three columns are
            not unit-length normals (colours, for instance).
    """
    if arr.ndim != 2 or arr.shape[1] not in (3, 6):
        raise InvalidPointCloudError(f"{what} must be an (N, 3) or (N, 6) array, got shape {arr.shape}")
    if arr.shape[1] == 3:
        return arr, None
    normals = arr[:, 3:]
    if np.issubdtype(normals.dtype, np.number):  # other dtypes are refused with the points
        lengths = np.linalg.norm(normals.astype(np.float64), axis=1)
        # NaN and zero rows are reported later, as such
        off = (np.abs(lengths - 1.0) > NORMAL_LENGTH_TOLERANCE) & (lengths > 1e-12)
        if off.any():
            first = int(np.flatnonzero(off)[0])
            raise InvalidPointCloudError(
                f"{what} is an (N, 6) array but columns 3-5 are not unit normals ({int(off.sum())} rows, e.g. "
                f"row {first} has length {lengths[first]:.4g}): for xyz + colours pass arr[:, :3] (normals are "
                "then estimated); for normals of other lengths pass graphite_features.io.PointSet(xyz, normals)")
    return arr[:, :3], normals


def sample_mesh_surface(mesh, name: str = "mesh") -> PointSet:
    """``MESH_SAMPLE_COUNT`` points sampled uniformly on a ``trimesh.Trimesh`` (seed 0), with face normals.

    The one sampling rule for meshes, whether given as objects or as files.

    Raises:
        InvalidPointCloudError: the mesh has no faces or no area.
    """
    import trimesh

    if len(mesh.faces) == 0 or mesh.area <= 0:
        raise InvalidPointCloudError(f"{name} is a triangle mesh with no surface area to sample")
    pts, face_idx = trimesh.sample.sample_surface(mesh, MESH_SAMPLE_COUNT, seed=0)
    return PointSet(np.asarray(pts, dtype=np.float64), np.asarray(mesh.face_normals, dtype=np.float64)[face_idx])


def _ply_has_faces(path: Path) -> bool:
    """Whether a PLY file's header declares a non-empty face element (read from the header only)."""
    with open(path, "rb") as f:
        header = f.read(65536).split(b"end_header", 1)[0]
    for line in header.splitlines():
        words = line.split()
        if len(words) == 3 and words[0] == b"element" and words[1] == b"face":
            return words[2].isdigit() and int(words[2]) > 0
    return False


def _read_mesh(path: Path) -> PointSet:
    """Read a mesh file with trimesh and sample its surface (:func:`sample_mesh_surface`)."""
    import trimesh

    try:
        mesh = trimesh.load(path, force="mesh")
    except Exception as exc:  # trimesh raises many types for malformed files
        raise InvalidPointCloudError(f"mesh file {str(path)!r} could not be read: {type(exc).__name__}") from exc
    if not isinstance(mesh, trimesh.Trimesh):
        raise InvalidPointCloudError(f"mesh file {str(path)!r} holds no triangle mesh")
    return sample_mesh_surface(mesh, f"mesh file {str(path)!r}")


def _clean_array(a: np.ndarray, what: str) -> np.ndarray:
    """Validate dtype, shape and finiteness; return a float64 C-contiguous copy."""
    a = np.asarray(a)
    if a.dtype == object or not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)) or a.dtype == bool:
        raise InvalidPointCloudError(f"{what} must have a real numeric dtype (float or int), got {a.dtype}")
    if a.ndim != 2 or a.shape[1] != 3:
        raise InvalidPointCloudError(f"{what} must have shape (N, 3), got {a.shape}")
    out = np.array(a, dtype=np.float64, order="C", copy=True)
    bad = ~np.isfinite(out).all(axis=1)
    if bad.any():
        first = int(np.flatnonzero(bad)[0])
        raise InvalidPointCloudError(
            f"{what} contain {int(bad.sum())} rows with NaN or inf (first at index {first}); "
            "remove them first, e.g. pcd.remove_non_finite_points() or pts[np.isfinite(pts).all(1)]"
        )
    return out


def read_point_cloud(path: str | os.PathLike) -> PointSet:
    """Read a cloud file into a :class:`PointSet`, failing loudly where Open3D returns an empty cloud.

    A file holding a triangle mesh (a .ply with faces, .obj, .stl, .off) is sampled on its
    surface exactly as a ``trimesh.Trimesh`` object is (:func:`sample_mesh_surface`:
    ``MESH_SAMPLE_COUNT`` points, face normals), not read as its vertices.

    Args:
        path: .ply, .pcd, .xyz, .xyzn, .xyzrgb, .pts (through Open3D), .npy ((N, 3) or (N, 6)
            xyz + unit normals), .las, .laz, .e57 (:mod:`graphite_features.io.readers`), or a mesh file.

    Returns:
        PointSet with ``points`` (N, 3) float64, unit ``normals`` (N, 3) float64 or None, and the
        sensor ``viewpoint`` (3,) when the file holds one; checked as :func:`as_point_set` checks.

    Raises:
        InvalidPointCloudError: missing file, unsupported suffix, unreadable or empty file.
    """
    path = Path(path)
    return as_point_set(_read_raw(path), name=f"point cloud file {str(path)!r}")


def _read_raw(path: Path) -> PointSet:
    """The file's arrays as stored (see :func:`read_point_cloud`)."""
    if not path.is_file():
        raise InvalidPointCloudError(f"point cloud file {str(path)!r} does not exist")
    suffix = path.suffix.lower()
    if suffix not in SUPPORTED_SUFFIXES:
        raise InvalidPointCloudError(f"point cloud file {str(path)!r}: unsupported suffix {suffix!r}; use one of {SUPPORTED_SUFFIXES}")
    if path.stat().st_size == 0:
        raise InvalidPointCloudError(f"point cloud file {str(path)!r} is empty (0 bytes)")
    if suffix in SURVEY_SUFFIXES:
        from .readers import read_e57, read_las  # imported on use: readers imports PointSet from this module

        return read_e57(path) if suffix == ".e57" else read_las(path)
    if suffix == ".npy":
        try:
            arr = np.load(path, allow_pickle=False)
        except Exception as exc:  # numpy raises several types for malformed files
            raise InvalidPointCloudError(f"point cloud file {str(path)!r} is not a readable .npy array: {exc}") from exc
        return PointSet(*split_columns(arr, f"point cloud file {str(path)!r}"))
    if suffix in MESH_SUFFIXES or (suffix == ".ply" and _ply_has_faces(path)):
        return _read_mesh(path)
    # Open3D prints its own warning for unreadable files; the error raised below says it better.
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        pcd = o3d.io.read_point_cloud(str(path), format="auto", remove_nan_points=False, remove_infinite_points=False)
    if pcd.is_empty():
        raise InvalidPointCloudError(f"point cloud file {str(path)!r} could not be read or holds no points")
    viewpoint = read_pcd_viewpoint(path) if suffix == ".pcd" else None
    return PointSet(np.asarray(pcd.points).copy(), np.asarray(pcd.normals).copy() if pcd.has_normals() else None, viewpoint)


def read_pcd_viewpoint(path: str | os.PathLike) -> np.ndarray | None:
    """The sensor position (3,) of a PCD file's ``VIEWPOINT tx ty tz qw qx qy qz`` header line, or None.

    PCL and Open3D write ``VIEWPOINT 0 0 0 1 0 0 0`` (a sensor at the origin) into every PCD
    file, so a file with the default line says the cloud is in its sensor's frame. A header
    without the line, or with a malformed one, gives None. Only the header (the lines before
    ``DATA``) is read.
    """
    with open(path, "rb") as f:
        for _ in range(32):  # the PCD header has 11 lines; a few comments may come first
            raw = f.readline()
            if not raw:
                break
            words = raw.decode("ascii", errors="replace").split()
            if not words:
                continue
            if words[0].upper() == "DATA":
                break
            if words[0].upper() == "VIEWPOINT":
                try:
                    values = [float(v) for v in words[1:8]]
                except ValueError:
                    return None
                return np.array(values[:3]) if len(values) == 7 and np.all(np.isfinite(values)) else None
    return None


def estimate_normals(points: np.ndarray, radius: float | None = None, max_nn: int = 30) -> np.ndarray:
    """Estimate unit normals with Open3D (hybrid search if ``radius`` is given, else kNN).

    Args:
        points: (N, 3) float64.
        radius: search radius in the cloud's units, or None for ``max_nn`` nearest neighbours.
        max_nn: neighbour cap.

    Returns:
        (N, 3) float64 unit normals. Their sign is arbitrary: Graphite orients them per patch.
    """
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    param = (o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=max_nn) if radius
             else o3d.geometry.KDTreeSearchParamKNN(knn=max_nn))
    pcd.estimate_normals(param)
    normals = np.asarray(pcd.normals).copy()
    lengths = np.linalg.norm(normals, axis=1)
    # Isolated points get a zero normal from Open3D; give them an arbitrary unit one.
    normals[lengths < 1e-12] = (0.0, 0.0, 1.0)
    return normals / np.linalg.norm(normals, axis=1, keepdims=True)


def orient_normals(points: np.ndarray, normals: np.ndarray, viewpoint) -> np.ndarray:
    """A copy of ``normals`` (N, 3) with each one flipped to face ``viewpoint`` (3,) from its point (N, 3)."""
    away = np.einsum("ij,ij->i", np.asarray(viewpoint, dtype=np.float64)[None, :] - points, normals) < 0
    return np.where(away[:, None], -normals, normals)


def to_legacy_point_cloud(points: np.ndarray, normals: np.ndarray | None = None) -> o3d.geometry.PointCloud:
    """Build a new legacy Open3D cloud from (N, 3) float64 arrays."""
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64)))
    if normals is not None:
        pcd.normals = o3d.utility.Vector3dVector(np.ascontiguousarray(normals, dtype=np.float64))
    return pcd


def to_open3d_feature(descriptors: np.ndarray) -> o3d.pipelines.registration.Feature:
    """Wrap (N, D) descriptors as an Open3D ``Feature`` (whose ``data`` is (D, N) float64)."""
    descriptors = np.asarray(descriptors)
    if descriptors.ndim != 2:
        raise InvalidArgumentError(f"descriptors must be (N, D), got shape {descriptors.shape}")
    feature = o3d.pipelines.registration.Feature()
    feature.data = np.ascontiguousarray(descriptors.T, dtype=np.float64)
    return feature
