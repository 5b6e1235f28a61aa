"""register's cascade: the first pass's patches, its acceptance rule, and the escalation that gives the full stages' result."""

import dataclasses

import numpy as np
import pytest
from conftest import data_path, rigid

import graphite_features as gf
from graphite_features.cascade import first_pass_positions, join_radii, solve_first_pass
from graphite_features.errors import InvalidArgumentError
from graphite_features.io.conversion import PointSet
from graphite_features.metrics import relative_pose_errors
from graphite_features.pipeline import describe_cloud, pick_seeds, prepare_cloud
from graphite_features.registration import register_described


@pytest.fixture(scope="module")
def object_pair(duck_cloud):
    T = rigid(seed=5, translation=(0.2, -0.1, 0.3))
    src = np.ascontiguousarray(duck_cloud[:, :3])
    return src, src[np.random.default_rng(0).permutation(len(src))] @ T[:3, :3].T + T[:3, 3], T


def _prepared(points):
    return PointSet(points, np.tile([0.0, 0.0, 1.0], (len(points), 1)), None)


def _planted(count=200, inliers=60, seed=0):
    """Two clouds and first-pass features whose descriptors match ``inliers`` true correspondences under ``T``."""
    rng = np.random.default_rng(seed)
    src = rng.uniform(-1, 1, (count, 3))
    T = rigid(seed=seed + 1, translation=(0.3, 0.1, -0.2))
    tgt = src @ T[:3, :3].T + T[:3, 3]
    tgt[inliers:] = rng.uniform(-1, 1, (count - inliers, 3))  # the rest match nothing
    desc = rng.standard_normal((count, 32)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    idx = np.arange(count)
    return _prepared(src), _prepared(tgt), (desc, idx), (desc.copy(), idx), T


def test_first_pass_positions_pick_spread_seeds_among_the_seeds():
    points = np.random.default_rng(0).uniform(0, 1, (2000, 3))
    seeds = np.sort(np.random.default_rng(1).choice(2000, 300, replace=False))
    pos = first_pass_positions(points, seeds, 50)
    assert len(pos) == 50 and len(np.unique(pos)) == 50 and np.all(np.diff(pos) > 0)
    assert pos.max() < 300
    spread = np.linalg.norm(points[seeds[pos]][:, None] - points[seeds[pos]][None], axis=2)
    np.fill_diagonal(spread, np.inf)
    assert spread.min(axis=1).mean() > 0.1  # farthest points, not a clump


def test_a_well_supported_first_pass_is_accepted():
    src, tgt, fs, ft, T = _planted(inliers=60)
    found = solve_first_pass(src, tgt, fs, ft, 0.01, gf.RegistrationConfig(cascade_support=25))
    assert found.accepted and found.reason == "" and found.support == 60
    rre, rte = relative_pose_errors(found.transformation, T)
    assert rre < 1e-3 and rte < 1e-6


def test_a_weakly_supported_first_pass_is_turned_down():
    src, tgt, fs, ft, _ = _planted(inliers=20)
    found = solve_first_pass(src, tgt, fs, ft, 0.01, gf.RegistrationConfig(cascade_support=25))
    assert not found.accepted and found.support == 20 and "support 20 < 25" in found.reason


def test_a_first_pass_that_breaks_the_free_space_is_turned_down():
    """Two scans of one wall 2 m ahead of their sensors; 60 planted matches say the wall is 1 m nearer in the
    target, where its sensor saw through: the pose is well supported and turned down, unless no sensor is known."""
    g = np.linspace(-1, 1, 40)
    wall = np.stack(np.meshgrid(g, g), axis=-1).reshape(-1, 2)
    src = np.column_stack([wall, np.full(len(wall), 2.0)])
    moved = src[:60] - [0.0, 0.0, 1.0]
    tgt = np.concatenate([src, moved])
    rng = np.random.default_rng(0)
    desc_s = rng.standard_normal((len(src), 32)).astype(np.float32)
    desc_t = rng.standard_normal((len(tgt), 32)).astype(np.float32)
    desc_t[len(src):] = desc_s[:60]
    fs, ft = (desc_s, np.arange(len(src))), (desc_t, np.arange(len(tgt)))
    config = gf.RegistrationConfig(cascade_support=25)
    found = solve_first_pass(_prepared(src), _prepared(tgt), fs, ft, 0.05, config, sensors=(np.zeros(3), np.zeros(3)))
    assert found.support >= 60 and not found.accepted and "free-space violation" in found.reason
    assert solve_first_pass(_prepared(src), _prepared(tgt), fs, ft, 0.05, config).accepted


def test_too_few_matches_turn_the_first_pass_down():
    src, tgt, fs, ft, _ = _planted(count=2, inliers=2)
    found = solve_first_pass(src, tgt, fs, ft, 0.01, gf.RegistrationConfig())
    assert not found.accepted and "mutual matches" in found.reason


def test_radii_joined_after_the_fact_equal_one_call(object_pair, object_extractor):
    src = object_pair[0]
    ext = object_extractor.replace(num_seeds=60, radius_scales=(1.0, 0.75, 0.5), num_threads=1)
    ps = ext.prepare(src)
    seeds = np.arange(0, len(ps.points), len(ps.points) // 60)[:60]
    together = ext.describe(ps, seeds, keypoints=False).descriptors
    apart = ext.describe(ps, seeds, keypoints=False, joined=False).descriptors
    np.testing.assert_array_equal(join_radii(np.split(apart, 3, axis=1)), together)
    first = ext.replace(radius_scales=(1.0,)).describe(ps, seeds, keypoints=False).descriptors
    np.testing.assert_array_equal(first, apart[:, :32])


def _stages(src, tgt, features, config):
    seen = []
    result = gf.register(src, tgt, 0.05, features=features, config=config, num_threads=1,
                         progress=lambda stage, done, total: seen.append(stage))
    return result, set(seen)


def test_an_accepted_first_pass_skips_the_full_stages(object_pair, object_extractor):
    src, tgt, T = object_pair
    features = object_extractor.replace(num_seeds=300, radius_scales=(1.0, 0.75))
    config = gf.RegistrationConfig(cascade_num_seeds=150, cascade_support=5)
    result, stages = _stages(src, tgt, features, config)
    assert "RANSAC" not in stages and "ICP" in stages
    rre, rte = relative_pose_errors(result.transformation, T)
    assert rre < 2.0 and rte < 0.02


def test_a_turned_down_first_pass_gives_the_full_stages_result(object_pair, object_extractor):
    src, tgt, _ = object_pair
    features = object_extractor.replace(num_seeds=300, radius_scales=(1.0, 0.75))
    config = gf.RegistrationConfig(cascade_num_seeds=150, cascade_support=10**6)
    calls = []
    escalated = gf.register(src, tgt, 0.05, features=features, config=config, num_threads=1, progress=lambda *a: calls.append(a))
    stages = {stage for stage, _, _ in calls}
    assert "RANSAC" in stages and "first pass" in stages
    for name in ("describing source", "describing target"):  # the first pass's patches, then every seed at both radii
        counts = [(done, total) for stage, done, total in calls if stage == name]
        assert counts[-1][0] == counts[-1][1] == 2 * counts[-1][1] // 2 and counts[-1][1] > counts[0][1]
    full, _ = _stages(src, tgt, features, dataclasses.replace(config, cascade=False))
    np.testing.assert_array_equal(np.asarray(escalated.transformation), np.asarray(full.transformation))
    assert escalated.fitness == full.fitness


def test_register_described_runs_the_first_pass_as_register_does(object_pair, object_extractor):
    src, tgt, _ = object_pair
    features = object_extractor.replace(num_seeds=300, radius_scales=(1.0, 0.75), num_threads=1)
    config = gf.RegistrationConfig(cascade_num_seeds=150, cascade_support=5)
    clouds = [prepare_cloud(c, 0.05, config=config) for c in (src, tgt)]
    seeds = [pick_seeds(c, features, config=config, seed=k) for k, c in enumerate(clouds)]
    full = [describe_cloud(c, s, features=features, voxel_size=0.05, config=config) for c, s in zip(clouds, seeds)]
    one = features.replace(radius_scales=(1.0,))
    first = [describe_cloud(c, s[first_pass_positions(c.points, s, 150)], features=one, voxel_size=0.05, config=config)
             for c, s in zip(clouds, seeds)]
    composed = register_described(*clouds, *full, 0.05, first_pass=first, config=config, num_threads=1)
    direct = gf.register(src, tgt, 0.05, features=features, config=config, num_threads=1)
    np.testing.assert_array_equal(np.asarray(composed.transformation), np.asarray(direct.transformation))
    with pytest.raises(InvalidArgumentError, match="first_pass\\[1\\] must be descriptors"):
        register_described(*clouds, *full, 0.05, first_pass=(first[0], (first[1][0], first[1][1][:3])), config=config)


@pytest.mark.parametrize("bad, message", [({"cascade": 1}, "cascade must be True or False"),
                                          ({"cascade_num_seeds": 0}, "cascade_num_seeds"),
                                          ({"cascade_support": -1}, "cascade_support")])
def test_the_cascade_options_are_checked(bad, message):
    with pytest.raises(InvalidArgumentError, match=message):
        gf.RegistrationConfig(**bad)


def test_the_real_pair_registers_in_the_first_pass():
    folder = data_path("scans", "3dmatch_pair")
    src, ref, gt = (np.load(folder / f) for f in ("src.npy", "ref.npy", "gt.npy"))
    result, stages = _stages_real(src, ref)
    assert "RANSAC" not in stages and {"first pass", "ICP"} <= stages
    rre, rte = relative_pose_errors(result.transformation, gt)
    assert rre < 5.0 and rte < 0.1


def _stages_real(src, ref):
    seen = []
    result = gf.register(src, ref, voxel_size=0.025, viewpoint=(0, 0, 0), progress=lambda stage, done, total: seen.append(stage))
    return result, set(seen)
