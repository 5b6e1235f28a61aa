"""compute_graphite_feature is a drop-in for Open3D's compute_fpfh_feature."""

import numpy as np
import open3d as o3d
import pytest

import graphite_features as gf
from graphite_features.errors import InvalidArgumentError
from graphite_features.io import to_open3d_feature

reg = o3d.pipelines.registration


@pytest.fixture(scope="module")
def down_cloud(duck_cloud):
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(duck_cloud[:, :3]))
    pcd.normals = o3d.utility.Vector3dVector(duck_cloud[:, 3:])
    return pcd.voxel_down_sample(0.04)


def test_feature_shape_and_columns(down_cloud, object_extractor):
    param = o3d.geometry.KDTreeSearchParamHybrid(radius=0.3, max_nn=64)
    feat = gf.compute_graphite_feature(down_cloud, param, extractor=object_extractor)
    assert isinstance(feat, reg.Feature)
    assert feat.dimension() == 32 and feat.num() == len(down_cloud.points)
    assert feat.data.dtype == np.float64
    np.testing.assert_allclose(np.linalg.norm(feat.data, axis=0), 1.0, atol=1e-5)
    # the same numbers as the extractor's, column per point
    ref = object_extractor.replace(patch_radius=0.3, patch_size=64).compute(down_cloud, seeds="all")
    np.testing.assert_allclose(feat.data.T, ref.descriptors, atol=1e-7)
    sub = gf.compute_graphite_feature(down_cloud, param, indices=[3, 1, 4], extractor=object_extractor)
    np.testing.assert_allclose(sub.data.T, ref.descriptors[[3, 1, 4]], atol=1e-7)


def test_search_param_kinds(down_cloud, object_extractor):
    g = o3d.geometry
    for param in (g.KDTreeSearchParamRadius(0.3), g.KDTreeSearchParamKNN(20)):
        assert gf.compute_graphite_feature(down_cloud, param, extractor=object_extractor).num() == len(down_cloud.points)
    # a radius alone keeps the model's own patch size
    by_radius = gf.compute_graphite_feature(down_cloud, g.KDTreeSearchParamRadius(0.3), extractor=object_extractor)
    own = object_extractor.replace(patch_radius=0.3, patch_size=object_extractor.settings.patch_size)
    np.testing.assert_allclose(by_radius.data.T, own.compute_descriptors(down_cloud, seeds="all"), atol=1e-7)
    with pytest.raises(InvalidArgumentError, match="search_param"):
        gf.compute_graphite_feature(down_cloud, 0.3, extractor=object_extractor)


def test_usable_by_open3d_feature_matching(down_cloud, object_extractor):
    param = o3d.geometry.KDTreeSearchParamHybrid(radius=0.3, max_nn=64)
    f = gf.compute_graphite_feature(down_cloud, param, extractor=object_extractor)
    T = np.eye(4)
    T[:3, 3] = (0.05, 0, 0)
    moved = o3d.geometry.PointCloud(down_cloud).transform(T)
    g = gf.compute_graphite_feature(moved, param, extractor=object_extractor)
    ransac = reg.registration_ransac_based_on_feature_matching(
        down_cloud, moved, f, g, True, 0.05, reg.TransformationEstimationPointToPoint(False), 3, [],
        reg.RANSACConvergenceCriteria(10000, 0.999))
    assert ransac.fitness > 0.9  # identical descriptors on a translated copy: RANSAC must find it
    np.testing.assert_allclose(ransac.transformation, T, atol=1e-6)
    fgr = reg.registration_fgr_based_on_feature_matching(
        down_cloud, moved, f, g, reg.FastGlobalRegistrationOption(maximum_correspondence_distance=0.05))
    assert fgr.transformation.shape == (4, 4)


def test_to_open3d_feature_transposes():
    d = np.arange(12, dtype=np.float32).reshape(4, 3)
    f = to_open3d_feature(d)
    assert f.dimension() == 3 and f.num() == 4
    np.testing.assert_array_equal(f.data, d.T)


def test_default_extractor_uses_the_default_model_and_is_cached(down_cloud):
    from graphite_features.features import _cached_extractor

    param = o3d.geometry.KDTreeSearchParamHybrid(radius=0.6, max_nn=64)
    a = gf.compute_graphite_feature(down_cloud, param)
    b = gf.compute_graphite_feature(down_cloud, param)
    assert a.dimension() == 32 and a.num() == len(down_cloud.points)
    np.testing.assert_array_equal(a.data, b.data)
    assert _cached_extractor(None, 0.6, 64) is _cached_extractor(None, 0.6, 64)
    bundled = gf.GraphiteExtractor(patch_radius=0.6, patch_size=64).compute(down_cloud, seeds="all")
    np.testing.assert_array_equal(a.data.T.astype(np.float32), bundled.descriptors)


def test_without_a_search_param_the_model_sets_radius_and_size(down_cloud):
    ext = gf.GraphiteExtractor(weights="graphite-objects")
    feat = gf.compute_graphite_feature(down_cloud, None, weights="graphite-objects")
    direct = ext.compute_descriptors(down_cloud, seeds="all")
    np.testing.assert_array_equal(np.asarray(feat.data).T.astype(np.float32), direct)
    with pytest.raises(InvalidArgumentError, match="not both"):
        gf.compute_graphite_feature(down_cloud, None, weights="graphite-objects", extractor=ext)
