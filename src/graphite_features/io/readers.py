"""Readers for survey formats: LAS / LAZ (through ``laspy``) and E57 (through ``pye57``).

Both libraries are optional (``pip install "graphite-features[las]"`` or ``"graphite-features[e57]"``)
and imported only when such a file is read. :func:`~graphite_features.io.conversion.read_point_cloud`
dispatches here by suffix; each reader returns a :class:`~graphite_features.io.conversion.PointSet`
in float64, in the file's own units (metres for E57, the header's units for LAS).
"""

from __future__ import annotations

import importlib
import os
from pathlib import Path

import numpy as np

from ..errors import InvalidPointCloudError
from .conversion import PointSet


def _import_optional(module: str, extra: str, what: str):
    """Import ``module`` or raise InvalidPointCloudError naming the extra that installs it."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise InvalidPointCloudError(
            f"reading {what} files needs the {module!r} package: pip install \"graphite-features[{extra}]\""
        ) from exc


def _check_file(path: str | os.PathLike, what: str) -> Path:
    path = Path(path)
    if not path.is_file():
        raise InvalidPointCloudError(f"{what} file {str(path)!r} does not exist")
    if path.stat().st_size == 0:
        raise InvalidPointCloudError(f"{what} file {str(path)!r} is empty (0 bytes)")
    return path


def read_las(path: str | os.PathLike) -> PointSet:
    """Read a .las or .laz file: the scaled coordinates (the header's scale and offset applied).

    Returns:
        PointSet with ``points`` (N, 3) float64 in the file's units, no normals and no viewpoint
        (LAS records no sensor position).

    Raises:
        InvalidPointCloudError: missing, empty, corrupt file or one with no points; ``laspy`` missing, or
            no LAZ backend (``lazrs``) for a compressed file.
    """
    path = _check_file(path, "LAS")
    laspy = _import_optional("laspy", "las", "LAS/LAZ")
    if path.suffix.lower() == ".laz" and not laspy.LazBackend.detect_available():
        raise InvalidPointCloudError(
            f"reading LAZ file {str(path)!r} needs a LAZ backend (the 'lazrs' package): pip install \"graphite-features[las]\""
        )
    try:
        las = laspy.read(str(path))
    except Exception as exc:  # laspy raises LaspyException, struct.error, ValueError, ... on bad files
        raise InvalidPointCloudError(f"LAS file {str(path)!r} could not be read: {type(exc).__name__}: {exc}") from exc
    if len(las.points) == 0:
        raise InvalidPointCloudError(f"LAS file {str(path)!r} holds no points")
    return PointSet(np.column_stack([np.asarray(las.x, dtype=np.float64), np.asarray(las.y, dtype=np.float64),
                                     np.asarray(las.z, dtype=np.float64)]))


def read_e57(path: str | os.PathLike) -> PointSet:
    """Read an .e57 file: every scan merged into one cloud in the file's frame.

    Each scan's points (Cartesian, or converted from spherical range / azimuth / elevation when the
    scan has only those) are moved by the scan's pose (unit quaternion ``w, x, y, z`` then
    translation; a scan without a pose is already in the file frame, as the E57 standard says).
    Points whose ``cartesianInvalidState`` (``sphericalInvalidState`` for spherical scans) is not 0
    are dropped.

    Returns:
        PointSet with ``points`` (N, 3) float64 in metres and no normals. ``viewpoint`` (3,) is the
        scan's translation (the sensor position in the file frame) when the file holds exactly one
        scan; with several scans there is no single sensor position and ``viewpoint`` is None.

    Raises:
        InvalidPointCloudError: missing, empty, corrupt file or one with no valid points, a scan without
            coordinates, a zero-length pose quaternion; ``pye57`` missing.
    """
    path = _check_file(path, "E57")
    pye57 = _import_optional("pye57", "e57", "E57")
    clouds, translations = [], []
    try:
        with pye57.E57(str(path), mode="r") as e57:
            for index in range(e57.scan_count):
                header = e57.get_header(index)
                rotation, translation = _scan_pose(header.node, f"E57 file {str(path)!r} scan {index}")
                translations.append(translation)
                if header.point_count == 0:
                    continue
                local = _scan_points(e57, header, index, f"E57 file {str(path)!r} scan {index}")
                clouds.append(local @ rotation.T + translation)
    except InvalidPointCloudError:
        raise
    except Exception as exc:  # libE57 raises E57Exception, pye57 bare Exception / ValueError
        raise InvalidPointCloudError(f"E57 file {str(path)!r} could not be read: {type(exc).__name__}: {exc}") from exc
    points = np.concatenate(clouds) if clouds else np.zeros((0, 3))
    if len(points) == 0:
        raise InvalidPointCloudError(f"E57 file {str(path)!r} holds no valid points ({len(translations)} scans)")
    viewpoint = translations[0] if len(translations) == 1 else None
    return PointSet(np.ascontiguousarray(points, dtype=np.float64), None, viewpoint)


def _scan_points(e57, header, index: int, what: str) -> np.ndarray:
    """(M, 3) float64 valid points of one scan in its own frame (spherical ones converted)."""
    fields = set(header.point_fields)
    if {"cartesianX", "cartesianY", "cartesianZ"} <= fields:
        data = e57.read_scan(index, transform=False, ignore_missing_fields=True)  # drops cartesianInvalidState != 0
        return np.column_stack([data["cartesianX"], data["cartesianY"], data["cartesianZ"]]).astype(np.float64)
    if {"sphericalRange", "sphericalAzimuth", "sphericalElevation"} <= fields:
        data = e57.read_scan(index, transform=False, ignore_missing_fields=True)  # drops sphericalInvalidState != 0
        return _spherical_to_cartesian(data["sphericalRange"], data["sphericalAzimuth"], data["sphericalElevation"])
    raise InvalidPointCloudError(f"{what} has no Cartesian or spherical coordinates (fields {sorted(fields)})")


def _spherical_to_cartesian(range_: np.ndarray, azimuth: np.ndarray, elevation: np.ndarray) -> np.ndarray:
    """E57 spherical coordinates to Cartesian (M, 3) float64.

    Args:
        range_: (M,) distances from the sensor, metres.
        azimuth: (M,) angles in the xy plane from +x towards +y, radians.
        elevation: (M,) angles above the xy plane, radians.
    """
    r, az, el = (np.asarray(a, dtype=np.float64) for a in (range_, azimuth, elevation))
    return np.column_stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)])


def _scan_pose(node, what: str) -> tuple[np.ndarray, np.ndarray]:
    """(rotation (3, 3), translation (3,)) of a data3D scan node; identity parts where the pose omits them.

    The quaternion and translation are read by name: the E57 standard does not fix the order of a
    structure's children, so reading them by position (as ``pye57.ScanHeader.rotation`` does) is unsafe.
    """
    rotation, translation = np.eye(3), np.zeros(3)
    if not node.isDefined("pose"):
        return rotation, translation
    pose = node["pose"]
    if pose.isDefined("rotation"):
        q = np.array([pose["rotation"][k].value() for k in ("w", "x", "y", "z")], dtype=np.float64)
        norm = np.linalg.norm(q)
        if not np.isfinite(norm) or norm < 1e-12:
            raise InvalidPointCloudError(f"{what} has a pose quaternion of length {norm:.3g}")
        rotation = _quaternion_to_matrix(q / norm)
    if pose.isDefined("translation"):
        translation = np.array([pose["translation"][k].value() for k in ("x", "y", "z")], dtype=np.float64)
    return rotation, translation


def _quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) of a unit quaternion ``(w, x, y, z)``."""
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])
