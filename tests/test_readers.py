"""LAS / LAZ / E57 files read like PLY / PCD (graphite_features.io.readers), and the PCD VIEWPOINT header.

Every file is written by the test itself into tmp_path.
"""

from __future__ import annotations

import sys
import uuid

import numpy as np
import open3d as o3d
import pytest

from graphite_features.errors import InvalidPointCloudError
from graphite_features.io import readers
from graphite_features.io.conversion import SUPPORTED_SUFFIXES, as_point_set, read_point_cloud

laspy = pytest.importorskip("laspy")
pye57 = pytest.importorskip("pye57")

SCALE = 0.001


def _cloud(n: int = 50, seed: int = 0, centre=(0.0, 0.0, 0.0)) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-5.0, 5.0, (n, 3)) + np.asarray(centre)


def _write_las(path, points: np.ndarray, offset=(1000.0, 2000.0, 50.0)):
    header = laspy.LasHeader(point_format=3, version="1.2")
    header.scales = np.array([SCALE] * 3)
    header.offsets = np.asarray(offset)
    las = laspy.LasData(header)
    las.x, las.y, las.z = points[:, 0], points[:, 1], points[:, 2]
    las.write(str(path))
    return path


def _write_e57(path, scans):
    """scans: list of (points (N, 3), rotation (w, x, y, z) or None, translation (3,) or None, invalid (N,) or None)."""
    with pye57.E57(str(path), mode="w") as e57:
        for points, rotation, translation, invalid in scans:
            data = {"cartesianX": points[:, 0], "cartesianY": points[:, 1], "cartesianZ": points[:, 2]}
            if invalid is not None:
                data["cartesianInvalidState"] = np.asarray(invalid, dtype=np.int8)
            e57.write_scan_raw(data, rotation=None if rotation is None else np.asarray(rotation, dtype=float),
                               translation=None if translation is None else np.asarray(translation, dtype=float))
    return path


def _rot_z(angle: float) -> tuple[np.ndarray, np.ndarray]:
    """(quaternion (w, x, y, z), matrix (3, 3)) of a rotation by ``angle`` about +z."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([np.cos(angle / 2), 0.0, 0.0, np.sin(angle / 2)]), np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def test_survey_suffixes_are_supported():
    assert {".las", ".laz", ".e57"} <= set(SUPPORTED_SUFFIXES)


# --- LAS / LAZ -------------------------------------------------------------------------------------

@pytest.mark.parametrize("suffix", [".las", ".laz", ".LAS"])
def test_las_and_laz_round_trip_within_the_scale(tmp_path, suffix):
    points = _cloud(centre=(1000.0, 2000.0, 50.0))
    path = _write_las(tmp_path / f"cloud{suffix}", points)
    ps = read_point_cloud(path)
    assert ps.points.dtype == np.float64 and ps.points.shape == (50, 3)
    assert np.abs(ps.points - points).max() <= SCALE / 2 + 1e-9
    assert ps.normals is None and ps.viewpoint is None


def test_laz_file_is_really_compressed(tmp_path):
    points = _cloud(2000, seed=1)
    las_size = _write_las(tmp_path / "a.las", points).stat().st_size
    laz_size = _write_las(tmp_path / "a.laz", points).stat().st_size
    assert laz_size < las_size
    np.testing.assert_allclose(read_point_cloud(tmp_path / "a.laz").points, read_point_cloud(tmp_path / "a.las").points, rtol=0, atol=0)


def test_las_applies_scale_and_offset(tmp_path):
    header = laspy.LasHeader(point_format=0, version="1.2")
    header.scales = np.array([0.01, 0.5, 2.0])
    header.offsets = np.array([10.0, -20.0, 300.0])
    las = laspy.LasData(header)
    las.X = np.array([0, 100, -3], dtype=np.int32)
    las.Y = np.array([0, 4, 7], dtype=np.int32)
    las.Z = np.array([1, 2, 3], dtype=np.int32)
    las.write(str(tmp_path / "raw.las"))
    expected = np.array([[10.0, -20.0, 302.0], [11.0, -18.0, 304.0], [9.97, -16.5, 306.0]])
    np.testing.assert_allclose(readers.read_las(tmp_path / "raw.las").points, expected, atol=1e-12)


def test_as_point_set_on_a_las_file(tmp_path):
    points = _cloud(centre=(1000.0, 2000.0, 50.0))
    ps = as_point_set(_write_las(tmp_path / "cloud.laz", points), min_points=10)
    assert ps.points.shape == (50, 3) and ps.normals is None and ps.viewpoint is None
    assert np.abs(ps.points - points).max() <= SCALE / 2 + 1e-9


def test_las_without_points_is_refused(tmp_path):
    _write_las(tmp_path / "none.las", np.zeros((0, 3)))
    with pytest.raises(InvalidPointCloudError, match="holds no points"):
        read_point_cloud(tmp_path / "none.las")


@pytest.mark.parametrize("suffix", [".las", ".laz"])
def test_corrupt_and_empty_las_files_are_refused(tmp_path, suffix):
    (tmp_path / f"empty{suffix}").write_bytes(b"")
    with pytest.raises(InvalidPointCloudError, match="empty"):
        read_point_cloud(tmp_path / f"empty{suffix}")
    with pytest.raises(InvalidPointCloudError, match="empty"):
        readers.read_las(tmp_path / f"empty{suffix}")
    (tmp_path / f"bad{suffix}").write_bytes(b"this is not a LAS file" * 20)
    with pytest.raises(InvalidPointCloudError, match="could not be read"):
        read_point_cloud(tmp_path / f"bad{suffix}")


def test_truncated_las_is_refused(tmp_path):
    path = _write_las(tmp_path / "cut.las", _cloud(500))
    path.write_bytes(path.read_bytes()[:400])
    with pytest.raises(InvalidPointCloudError, match="could not be read"):
        read_point_cloud(path)


def test_missing_las_file_is_refused(tmp_path):
    with pytest.raises(InvalidPointCloudError, match="does not exist"):
        readers.read_las(tmp_path / "nowhere.las")


def test_missing_laspy_names_the_extra(tmp_path, monkeypatch):
    path = _write_las(tmp_path / "cloud.las", _cloud())
    monkeypatch.setitem(sys.modules, "laspy", None)  # import laspy now raises ImportError
    with pytest.raises(InvalidPointCloudError, match=r"needs the 'laspy' package: pip install \"graphite-features\[las\]\""):
        read_point_cloud(path)


def test_missing_laz_backend_names_the_extra(tmp_path, monkeypatch):
    path = _write_las(tmp_path / "cloud.laz", _cloud())
    monkeypatch.setattr(laspy.LazBackend, "detect_available", staticmethod(lambda: ()))
    with pytest.raises(InvalidPointCloudError, match=r"lazrs.*pip install \"graphite-features\[las\]\""):
        read_point_cloud(path)


# --- E57 -------------------------------------------------------------------------------------------

def test_e57_single_scan_is_posed_into_the_file_frame(tmp_path):
    local = _cloud(40, seed=2)
    quat, rot = _rot_z(np.pi / 3)
    translation = np.array([10.0, -4.0, 1.5])
    path = _write_e57(tmp_path / "one.e57", [(local, quat, translation, None)])
    ps = read_point_cloud(path)
    # pye57 stores coordinates in single precision
    np.testing.assert_allclose(ps.points, local @ rot.T + translation, atol=1e-5)
    np.testing.assert_allclose(ps.viewpoint, translation)
    assert ps.normals is None and ps.points.dtype == np.float64


def test_e57_two_scans_are_merged_without_a_viewpoint(tmp_path):
    a, b = _cloud(30, seed=3), _cloud(20, seed=4)
    quat, rot = _rot_z(-np.pi / 2)
    path = _write_e57(tmp_path / "two.e57", [(a, None, np.array([1.0, 2.0, 3.0]), None), (b, quat, np.array([-5.0, 0.0, 0.0]), None)])
    ps = read_point_cloud(path)
    expected = np.vstack([a + [1.0, 2.0, 3.0], b @ rot.T + [-5.0, 0.0, 0.0]])
    np.testing.assert_allclose(ps.points, expected, atol=1e-5)
    assert ps.viewpoint is None


def test_e57_drops_invalid_points(tmp_path):
    points = _cloud(10, seed=5)
    invalid = np.array([0, 2, 0, 1, 0, 0, 0, 0, 2, 0])
    path = _write_e57(tmp_path / "holes.e57", [(points, None, np.zeros(3), invalid)])
    np.testing.assert_allclose(readers.read_e57(path).points, points[invalid == 0], atol=1e-5)


def _write_spherical_e57(path, rae: np.ndarray, invalid: np.ndarray):
    """An E57 with one scan holding only spherical coordinates and no pose (pye57 writes Cartesian only)."""
    lib = pye57.libe57
    with pye57.E57(str(path), mode="w") as e57:
        imf = e57.image_file
        scan = lib.StructureNode(imf)
        scan.set("guid", lib.StringNode(imf, f"{{{uuid.uuid4()}}}"))
        proto = lib.StructureNode(imf)
        for name, lo, hi in (("sphericalRange", 0.0, 100.0), ("sphericalAzimuth", -4.0, 4.0), ("sphericalElevation", -2.0, 2.0)):
            proto.set(name, lib.FloatNode(imf, 0.0, lib.E57_DOUBLE, lo, hi))
        proto.set("sphericalInvalidState", lib.IntegerNode(imf, 0, 0, 2))
        points = lib.CompressedVectorNode(imf, proto, lib.VectorNode(imf, True))
        scan.set("points", points)
        e57.data3d.append(scan)
        data = {"sphericalRange": rae[:, 0], "sphericalAzimuth": rae[:, 1], "sphericalElevation": rae[:, 2],
                "sphericalInvalidState": invalid.astype(np.int8)}
        arrays, buffers = e57.make_buffers(list(data), len(rae))
        for name, values in data.items():
            arrays[name][:] = values
        writer = points.writer(buffers)
        writer.write(len(rae))
        writer.close()
    return path


def test_e57_spherical_scan_is_converted(tmp_path):
    rae = np.array([[1.0, 0.0, 0.0], [2.0, np.pi / 2, 0.0], [3.0, 0.0, np.pi / 2], [2.0, np.pi, np.pi / 4], [9.0, 1.0, 1.0]])
    path = _write_spherical_e57(tmp_path / "sph.e57", rae, np.array([0, 0, 0, 0, 2]))
    ps = read_point_cloud(path)
    r = np.sqrt(2.0)
    np.testing.assert_allclose(ps.points, [[1, 0, 0], [0, 2, 0], [0, 0, 3], [-r, 0, r]], atol=1e-12)
    np.testing.assert_allclose(ps.viewpoint, [0.0, 0.0, 0.0])  # no pose: the scan frame is the file frame


def test_quaternion_is_normalised():
    quat, rot = _rot_z(0.7)
    np.testing.assert_allclose(readers._quaternion_to_matrix(quat), rot, atol=1e-12)
    np.testing.assert_allclose(readers._quaternion_to_matrix(3.0 * quat / np.linalg.norm(3.0 * quat)), rot, atol=1e-12)


def test_e57_unnormalised_pose_quaternion(tmp_path):
    local = _cloud(10, seed=6)
    quat, rot = _rot_z(0.4)
    path = _write_e57(tmp_path / "scaled_q.e57", [(local, 2.0 * quat, np.zeros(3), None)])
    np.testing.assert_allclose(read_point_cloud(path).points, local @ rot.T, atol=1e-5)


def test_as_point_set_on_an_e57_file_keeps_the_viewpoint(tmp_path):
    local = _cloud(40, seed=7)
    path = _write_e57(tmp_path / "one.e57", [(local, None, np.array([0.5, 0.25, 2.0]), None)])
    ps = as_point_set(path, min_points=40)
    assert ps.points.shape == (40, 3)
    np.testing.assert_allclose(ps.viewpoint, [0.5, 0.25, 2.0])


def test_e57_without_scans_is_refused(tmp_path):
    with pye57.E57(str(tmp_path / "none.e57"), mode="w"):
        pass
    with pytest.raises(InvalidPointCloudError, match=r"holds no valid points \(0 scans\)"):
        read_point_cloud(tmp_path / "none.e57")


def test_e57_with_only_invalid_points_is_refused(tmp_path):
    # pye57's writer refuses a scan with no valid point, so write it by hand
    path = _write_spherical_e57(tmp_path / "void.e57", np.ones((4, 3)), np.full(4, 2))
    with pytest.raises(InvalidPointCloudError, match="no valid points"):
        read_point_cloud(path)


def test_corrupt_and_empty_e57_files_are_refused(tmp_path):
    (tmp_path / "empty.e57").write_bytes(b"")
    with pytest.raises(InvalidPointCloudError, match="empty"):
        readers.read_e57(tmp_path / "empty.e57")
    (tmp_path / "bad.e57").write_bytes(b"not an E57 file at all" * 200)
    with pytest.raises(InvalidPointCloudError, match="E57 file .* could not be read"):
        read_point_cloud(tmp_path / "bad.e57")
    good = _write_e57(tmp_path / "cut.e57", [(_cloud(300), None, None, None)])
    good.write_bytes(good.read_bytes()[:2000])
    with pytest.raises(InvalidPointCloudError, match="could not be read"):
        read_point_cloud(good)


def test_missing_pye57_names_the_extra(tmp_path, monkeypatch):
    path = _write_e57(tmp_path / "one.e57", [(_cloud(5), None, None, None)])
    monkeypatch.setitem(sys.modules, "pye57", None)
    with pytest.raises(InvalidPointCloudError, match=r"needs the 'pye57' package: pip install \"graphite-features\[e57\]\""):
        read_point_cloud(path)


# --- PCD VIEWPOINT header --------------------------------------------------------------------------

def test_pcd_viewpoint_header_is_read(tmp_path):
    path = tmp_path / "vp.pcd"
    path.write_text(
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
        "WIDTH 3\nHEIGHT 1\nVIEWPOINT 1 2 3 1 0 0 0\nPOINTS 3\nDATA ascii\n0 0 0\n1 0 0\n0 1 0.5\n"
    )
    ps = read_point_cloud(path)
    np.testing.assert_array_equal(ps.viewpoint, [1.0, 2.0, 3.0])
    np.testing.assert_allclose(ps.points, [[0, 0, 0], [1, 0, 0], [0, 1, 0.5]])
    np.testing.assert_array_equal(as_point_set(path).viewpoint, [1.0, 2.0, 3.0])


def test_open3d_pcd_has_the_origin_viewpoint(tmp_path):
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(_cloud(20, seed=8)))
    path = tmp_path / "o3d.pcd"
    assert o3d.io.write_point_cloud(str(path), pcd)
    np.testing.assert_array_equal(read_point_cloud(path).viewpoint, [0.0, 0.0, 0.0])
