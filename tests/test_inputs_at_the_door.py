"""Inputs checked at the door: describe(), the drop-in's indices, read_point_cloud's arrays, a caller's network, the result."""

import numpy as np
import pytest

import graphite_features as gf
from graphite_features.errors import InvalidArgumentError, InvalidPointCloudError
from graphite_features.io.conversion import PointSet


@pytest.fixture(scope="module")
def prepared():
    rng = np.random.default_rng(0)
    pts = rng.random((400, 3))
    ext = gf.GraphiteExtractor(weights="graphite-objects", patch_radius=0.3, num_seeds=10)
    return ext, ext.prepare(pts)


def test_describe_refuses_bad_seed_indices(prepared):
    ext, ps = prepared
    assert ext.describe(ps, np.array([0, 5, 399])).descriptors.shape == (3, 32)
    for bad, match in ((np.array([-1, 3]), r"\[0, 400\)"), (np.array([400]), r"\[0, 400\)"),
                       (np.array([0.0, 1.0]), "integer"), (np.array([[0, 1]]), "1-D")):
        with pytest.raises(InvalidArgumentError, match=match):
            ext.describe(ps, bad)


def test_describe_refuses_clouds_that_were_not_prepared(prepared):
    ext, ps = prepared
    with pytest.raises(InvalidArgumentError, match="normals"):
        ext.describe(PointSet(ps.points), np.array([0]))
    with pytest.raises(InvalidArgumentError, match="unit-length"):
        ext.describe(PointSet(ps.points, ps.normals * 2.0), np.array([0]))
    with pytest.raises(InvalidArgumentError, match="float64"):
        ext.describe(PointSet(ps.points.astype(np.float32), ps.normals), np.array([0]))
    with pytest.raises(InvalidArgumentError, match="PointSet"):
        ext.describe(ps.points, np.array([0]))


def test_drop_in_refuses_float_indices_instead_of_truncating():
    pts = np.random.default_rng(1).random((300, 3))
    with pytest.raises(InvalidArgumentError, match="integers"):
        gf.compute_graphite_feature(pts, None, indices=np.array([1.7, 2.2]), weights="graphite-objects")
    with pytest.raises(InvalidArgumentError, match="empty"):
        gf.compute_graphite_feature(pts, None, indices=[], weights="graphite-objects")


def test_read_point_cloud_returns_float64_and_unit_normals(tmp_path):
    arr = np.hstack([np.random.default_rng(2).random((50, 3)).astype(np.float32), np.tile([0.0, 0.0, 1.0], (50, 1))])
    np.save(tmp_path / "c.npy", arr)
    ps = gf.read_point_cloud(tmp_path / "c.npy")
    assert ps.points.dtype == np.float64 and ps.normals.dtype == np.float64
    np.testing.assert_allclose(np.linalg.norm(ps.normals, axis=1), 1.0)
    arr[3, 0] = np.nan
    np.save(tmp_path / "nan.npy", arr)
    with pytest.raises(InvalidPointCloudError, match="nan.npy"):
        gf.read_point_cloud(tmp_path / "nan.npy")


def test_result_indexes_like_the_tuple_it_unpacks_as(prepared):
    ext, ps = prepared
    result = ext.compute(ps.points)
    keypoints, descriptors, scores = result
    assert result[0] is keypoints and result[1] is descriptors and result[2] is scores and result[-1] is scores
    assert result[:2] == (keypoints, descriptors)


def test_fpfh_refuses_the_graphite_only_options():
    src = np.random.default_rng(3).random((300, 3))
    with pytest.raises(InvalidArgumentError, match="Graphite only"):
        gf.register(src, src, 0.05, features="fpfh", min_score=0.2)
    with pytest.raises(InvalidArgumentError, match="Graphite only"):
        gf.register(src, src, 0.05, features="fpfh", anchor="keypoints")


def test_register_record_keeps_register_s_warnings(monkeypatch):
    import warnings

    import open3d as o3d

    from graphite_features import batch, registration

    def warning_register(*args, **kwargs):
        warnings.warn("only 2 mutual matches; using one-way matches instead", gf.GraphiteWarning, stacklevel=2)
        return o3d.pipelines.registration.RegistrationResult()

    monkeypatch.setattr(registration, "register", warning_register)
    pts = np.random.default_rng(4).random((100, 3))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # nothing leaks out of register_record: it is in the record
        record = batch.register_record(pts, pts, voxel_size=0.05)
    assert record["warnings"] == ["only 2 mutual matches; using one-way matches instead"] and record["success"] is False
