"""The spatial-consistency filter: it finds the pose a few consistent correspondences share among many
wrong ones, returns rows of its input, refuses bad input, and ``register`` runs it when asked."""

import dataclasses

import numpy as np
import pytest
from conftest import data_path
from scipy.spatial.transform import Rotation

import graphite_features as gf
from graphite_features import consistency, pipeline
from graphite_features.errors import InvalidArgumentError
from graphite_features.pipeline import filter_consistent


def _correspondences(count: int, inlier_share: float, seed: int = 0):
    """(source (K, 3), target (K, 3), pose (4, 4), inlier mask (K,)): the inliers' targets are their
    sources moved by the pose plus 1 cm noise, the rest are uniform in a 5 m box."""
    rng = np.random.default_rng(seed)
    pose = np.eye(4)
    pose[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    pose[:3, 3] = (0.5, -1.0, 2.0)
    src = rng.uniform(0.0, 3.0, (count, 3))
    tgt = src @ pose[:3, :3].T + pose[:3, 3] + rng.normal(0.0, 0.01, (count, 3))
    inlier = rng.random(count) < inlier_share
    tgt[~inlier] = rng.uniform(-1.0, 4.0, ((~inlier).sum(), 3))
    return src, tgt, pose, inlier


def _rotation_error_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(a[:3, :3].T @ b[:3, :3]) - 1) / 2, -1, 1))))


@pytest.mark.parametrize("count, share", [(400, 0.05), (5000, 0.03)])
def test_the_few_consistent_correspondences_win_over_many_wrong_ones(count, share):
    """5 % and 3 % inliers: RANSAC's 3-samples would be all inliers once in 8000 and 37000 draws. The second
    case is larger than MAX_CORRESPONDENCES, so hypotheses come from a subsample and all rows are scored."""
    src, tgt, pose, inlier = _correspondences(count, share)
    result = consistency.consistent_correspondences(src, tgt, 0.1)
    assert _rotation_error_deg(result.transformation, pose) < 1.0
    assert np.linalg.norm(result.transformation[:3, 3] - pose[:3, 3]) < 0.02
    assert result.inliers.shape == (count,) and result.inliers.dtype == bool
    # every true inlier is kept; a wrong row lands within 0.1 m of its moved source only by chance
    assert result.inliers[inlier].all() and (result.inliers & ~inlier).sum() <= 0.002 * count


def test_the_subsample_of_a_large_set_is_seeded():
    src, tgt, _, _ = _correspondences(consistency.MAX_CORRESPONDENCES + 500, 0.05, seed=3)
    first, again = (consistency.consistent_correspondences(src, tgt, 0.1, seed=4) for _ in range(2))
    np.testing.assert_array_equal(first.transformation, again.transformation)


def test_weighted_rigid_transforms_recover_poses_and_never_reflect():
    rng = np.random.default_rng(1)
    poses = np.tile(np.eye(4), (3, 1, 1))
    poses[:, :3, :3] = Rotation.random(3, random_state=1).as_matrix()
    poses[:, :3, 3] = rng.normal(size=(3, 3))
    src = rng.normal(size=(3, 10, 3))
    tgt = np.einsum("bij,bnj->bni", poses[:, :3, :3], src) + poses[:, None, :3, 3]
    weights = rng.random((3, 10))
    weights[2] = 0.0  # all-zero weights: equal weights instead
    np.testing.assert_allclose(consistency.weighted_rigid_transforms(src, tgt, weights), poses, atol=1e-9)
    mirrored = consistency.weighted_rigid_transforms(src[:1], src[:1] * (-1.0, 1.0, 1.0), np.ones((1, 10)))
    assert np.isclose(np.linalg.det(mirrored[0, :3, :3]), 1.0)


def test_filter_consistent_returns_rows_of_its_input_and_leaves_it_alone():
    src, tgt, _, inlier = _correspondences(300, 0.1, seed=2)
    corres = np.stack([np.arange(300), np.arange(300)], axis=1)
    before = (src.copy(), tgt.copy(), corres.copy())
    kept = filter_consistent(src, tgt, corres, 0.1)
    assert kept.dtype == np.int32 and kept.shape[1] == 2
    assert set(map(tuple, kept)) <= set(map(tuple, corres)) and set(kept[:, 0]) >= set(np.flatnonzero(inlier))
    for a, b in zip(before, (src, tgt, corres)):
        np.testing.assert_array_equal(a, b)


def test_filter_consistent_keeps_everything_when_nothing_agrees_and_refuses_bad_input():
    # three correspondences whose lengths all disagree: no pose explains three of them
    src = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    tgt = np.array([[0.0, 0, 0], [3, 0, 0], [0, 7, 0]])
    corres = np.array([[0, 0], [1, 1], [2, 2]])
    np.testing.assert_array_equal(filter_consistent(src, tgt, corres, 0.1), corres)
    with pytest.raises(pipeline.RegistrationFailed, match="3 needed"):
        filter_consistent(src, tgt, corres[:2], 0.1)
    with pytest.raises(InvalidArgumentError, match="distance"):
        filter_consistent(src, tgt, corres, 0.0)


def test_the_config_switch_is_a_bool():
    assert gf.RegistrationConfig().consistency_distance_factor == 4.0
    with pytest.raises(InvalidArgumentError, match="consistency_filter must be True or False"):
        gf.RegistrationConfig(consistency_filter="yes")
    with pytest.raises(InvalidArgumentError, match="consistency_distance_factor"):
        gf.RegistrationConfig(consistency_distance_factor=0.0)


def test_register_with_the_filter_registers_the_real_pair():
    folder = data_path("scans", "3dmatch_pair")
    src, ref, pose = (np.load(folder / f) for f in ("src.npy", "ref.npy", "gt.npy"))
    cfg = dataclasses.replace(gf.RegistrationConfig(), consistency_filter=True)
    result = gf.register(src, ref, 0.025, features="fpfh", viewpoint=(0, 0, 0), config=cfg, num_threads=1)
    assert _rotation_error_deg(np.asarray(result.transformation), pose) < 5.0
    assert np.linalg.norm(np.asarray(result.transformation)[:3, 3] - pose[:3, 3]) < 0.1


def test_register_filters_by_default_and_refuses_a_non_bool_mutual_filter(monkeypatch):
    from graphite_features import registration

    calls = []
    real = registration.filter_consistent
    monkeypatch.setattr(registration, "filter_consistent", lambda *a, **kw: calls.append(a[3]) or real(*a, **kw))
    cloud = np.random.default_rng(0).uniform(0, 1, (600, 3))
    few = gf.RegistrationConfig(num_seeds=60, graphite_num_seeds=40)
    gf.register(cloud, cloud, 0.05, features="fpfh", config=few, icp=False, num_threads=1)
    gf.register(cloud, cloud, 0.05, features="fpfh", config=dataclasses.replace(few, consistency_filter=False), icp=False,
                num_threads=1)
    assert calls == [pytest.approx(4 * 0.05)]  # once, at consistency_distance_factor voxels
    with pytest.raises(InvalidArgumentError, match="mutual_filter must be True or False"):
        gf.register(cloud, cloud, 0.05, mutual_filter=None)
