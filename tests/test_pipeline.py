"""register's stages as public functions: composing them gives register's result, each refuses bad input."""

from pathlib import Path

import numpy as np
import pytest

import graphite_features as gf
from graphite_features import pipeline
from graphite_features.errors import InvalidArgumentError
from graphite_features.pipeline import (
    candidate_correspondences,
    describe_cloud,
    filter_consistent,
    match_correspondences,
    match_support,
    pick_seeds,
    prepare_cloud,
    refine_icp,
    solve_consensus,
    solve_ransac,
)

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def object_pair(duck_cloud):
    """The duck and its copy moved by T (4, 4), point for point."""
    angle = 0.4
    T = np.eye(4)
    T[:3, :3] = [[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]]
    T[:3, 3] = (0.2, -0.1, 0.3)
    src = np.ascontiguousarray(duck_cloud[:, :3], dtype=np.float64)
    return src, src @ T[:3, :3].T + T[:3, 3], T


def _compose(src, tgt, voxel, features, seed=0, viewpoint=None, cfg=None):
    """register's composition, written out as a caller of the stages writes it (and the pipeline's docstring shows)."""
    cfg = cfg or gf.RegistrationConfig()
    s, t = prepare_cloud(src, voxel, name="source"), prepare_cloud(tgt, voxel, name="target")
    described = [describe_cloud(c, pick_seeds(c, features, config=cfg, seed=seed + k), features=features, voxel_size=voxel,
                                config=cfg, viewpoint=viewpoint) for k, c in enumerate((s, t))]
    matches = match_correspondences(*described[0], *described[1])
    corres = matches
    if cfg.consistency_filter:
        corres = filter_consistent(s, t, matches, cfg.consistency_distance_factor * voxel, seed=seed)
    pose = solve_ransac(s, t, corres, cfg.ransac_distance_factor * voxel, config=cfg, seed=seed).transformation
    distance = cfg.consistency_distance_factor * voxel
    if cfg.estimator == "consensus" and match_support(s, t, matches, pose, distance) < cfg.weak_support:
        candidates = candidate_correspondences(*described[0], *described[1], k=cfg.match_candidates)
        pose = solve_consensus(s, t, candidates, distance, viewpoints=(viewpoint, viewpoint),
                               priors=np.asarray(pose)[None]).transformation
    return refine_icp(s, t, pose, cfg.icp_distance_factor * voxel, seed=seed, max_points=cfg.icp_points)


@pytest.mark.parametrize("estimator", ["consensus", "ransac"])
@pytest.mark.parametrize("kind", ["graphite", "fpfh"])
def test_the_stages_composed_give_register_s_result_bit_for_bit(kind, estimator, object_pair, object_extractor):
    src, tgt, _ = object_pair
    features = object_extractor.replace(num_seeds=120, num_threads=1) if kind == "graphite" else "fpfh"
    viewpoint = (0.0, 0.0, 3.0)
    cfg = gf.RegistrationConfig(estimator=estimator)
    composed = _compose(src, tgt, 0.05, features, seed=2, viewpoint=viewpoint, cfg=cfg)
    registered = gf.register(src, tgt, 0.05, features=features, seed=2, viewpoint=viewpoint, config=cfg, num_threads=1)
    np.testing.assert_array_equal(np.asarray(composed.transformation), np.asarray(registered.transformation))
    assert composed.fitness == registered.fitness


def test_prepare_cloud_keeps_the_input_and_refuses_an_oversized_voxel(object_pair):
    src = object_pair[0].copy()
    before = src.copy()
    ps = prepare_cloud(src, 0.05)
    np.testing.assert_array_equal(src, before)
    assert ps.points.dtype == np.float64 and np.allclose(np.linalg.norm(ps.normals, axis=1), 1.0)
    with pytest.raises(pipeline.TooFewPointsError, match=r"leaves only \d+ of the scan's \d+ points \(16 needed\); use a smaller"):
        prepare_cloud(src, 5.0, name="scan")
    with pytest.raises(InvalidArgumentError, match="voxel_size"):
        prepare_cloud(src, -1.0)


def test_describe_cloud_refuses_what_fpfh_has_not(object_pair, object_extractor):
    ps = prepare_cloud(object_pair[0], 0.05)
    seeds = np.arange(10)
    desc, where = describe_cloud(ps, seeds, features="fpfh", voxel_size=0.05)
    assert desc.shape == (10, 33) and np.array_equal(where, seeds)
    for bad in (dict(min_score=0.2), dict(anchor="keypoints")):
        with pytest.raises(InvalidArgumentError, match="Graphite only"):
            describe_cloud(ps, seeds, features="fpfh", voxel_size=0.05, **bad)
    with pytest.raises(InvalidArgumentError, match="GraphiteExtractor or 'fpfh'"):
        describe_cloud(ps, seeds, features="shot", voxel_size=0.05)
    for bad, message in ((dict(min_score=1.5), r"min_score must lie in \[0, 1\)"), (dict(anchor="centre"), "anchor must be")):
        with pytest.raises(InvalidArgumentError, match=message):
            describe_cloud(ps, seeds, features=object_extractor, voxel_size=0.05, **bad)


def test_match_correspondences_falls_back_aloud_and_fails_below_three():
    a = np.eye(4, dtype=np.float32)
    b = np.array([[1, 0, 0, 0], [0.9, 0.1, 0, 0], [0.8, 0.2, 0, 0]], dtype=np.float32)  # every b is nearest a[0]
    idx_a, idx_b = np.array([10, 11, 12, 13]), np.array([20, 21, 22])
    with pytest.warns(gf.GraphiteWarning, match="only 1 mutual matches; using one-way matches instead"):
        corres = match_correspondences(a, idx_a, b, idx_b)
    assert corres.dtype == np.int32 and set(corres[:, 0]) <= set(idx_a) and set(corres[:, 1]) <= set(idx_b)
    with pytest.raises(pipeline.RegistrationFailed, match="3 needed"):
        match_correspondences(a[:2], idx_a[:2], b, idx_b)


def test_solve_ransac_takes_arrays_and_repeats(object_pair):
    src, tgt, T = object_pair
    idx = np.arange(0, len(src), 7)
    corres = np.stack([idx, idx], axis=1)  # object_pair's target is the moved source, point for point
    runs = [np.asarray(solve_ransac(src, tgt, corres, 0.02, seed=5).transformation) for _ in range(2)]
    np.testing.assert_array_equal(runs[0], runs[1])
    np.testing.assert_allclose(runs[0], T, atol=1e-6)


def test_the_harness_and_the_speed_benchmark_solve_through_the_sdk():
    """No second copy of the pipeline: the benchmarks call Open3D's RANSAC and ICP only through the stages."""
    bench = ROOT / "benchmarks" / "graphite_bench"
    for path in sorted(bench.glob("*.py")):
        text = path.read_text()
        for call in (".registration_ransac_based_on_correspondence(", ".registration_icp("):
            assert call not in text, f"{path.name} calls {call} itself"


def test_ransac_scored_on_a_sample_finds_the_pose_and_scores_it_on_the_whole_source(object_pair):
    src, tgt, T = object_pair
    idx = np.arange(0, len(src), 7)
    wrong = np.random.default_rng(0).permutation(idx)[: len(idx) // 2]  # half as many outliers as inliers
    corres = np.concatenate([np.stack([idx, idx], axis=1), np.stack([wrong, np.roll(wrong, 5)], axis=1)])
    cfg = gf.RegistrationConfig(ransac_evaluation_points=200)
    sampled = solve_ransac(src, tgt, corres, 0.02, config=cfg, seed=5)
    np.testing.assert_allclose(np.asarray(sampled.transformation), T, atol=1e-6)
    legacy = [pipeline.to_legacy_point_cloud(p) for p in (src, tgt)]
    whole = pipeline.reg.evaluate_registration(*legacy, 0.02, sampled.transformation)
    assert sampled.fitness == pytest.approx(whole.fitness) and sampled.fitness > 0.99
    assert np.asarray(sampled.correspondence_set)[:, 0].max() > 200 + len(idx)  # indices into the whole source


def test_ransac_evaluation_cloud_puts_the_correspondences_points_first():
    rng = np.random.default_rng(1)
    points = rng.random((500, 3))
    cloud = pipeline.to_legacy_point_cloud(points)
    corres = np.array([[40, 1], [7, 2], [40, 3], [499, 4]], dtype=np.int32)
    scored, remapped = pipeline.ransac_evaluation_cloud(cloud, corres, 100, seed=3)
    scored_points = np.asarray(scored.points)
    assert len(scored_points) == 3 + 100 and len(np.unique(scored_points, axis=0)) == 103
    np.testing.assert_array_equal(scored_points[remapped[:, 0]], points[corres[:, 0]])
    np.testing.assert_array_equal(remapped[:, 1], corres[:, 1])
    again, _ = pipeline.ransac_evaluation_cloud(cloud, corres, 100, seed=3)
    np.testing.assert_array_equal(np.asarray(again.points), scored_points)
    for count in ("all", 497, 10_000):  # every point, or no fewer points than the cloud has: the inputs themselves
        same, same_corres = pipeline.ransac_evaluation_cloud(cloud, corres, count)
        assert same is cloud and same_corres is corres


@pytest.mark.parametrize("bad", [0, -5, 2.5, True, "2000"])
def test_ransac_evaluation_points_must_be_a_positive_integer(bad):
    with pytest.raises(InvalidArgumentError, match="ransac_evaluation_points must be an integer >= 1 or 'all'"):
        gf.RegistrationConfig(ransac_evaluation_points=bad)


def test_the_harness_scores_ransac_on_every_keypoint():
    """The harness's registration recall must not move with register's RANSAC default."""
    from graphite_bench.pair_protocol import RansacSettings

    assert RansacSettings().config().ransac_evaluation_points == "all"


def test_icp_on_a_subsample_is_scored_on_the_whole_source(object_pair):
    src, tgt, T = object_pair
    s, t = prepare_cloud(src, 0.02), prepare_cloud(tgt, 0.02)
    start = T.copy()
    start[:3, 3] += 0.01
    every = refine_icp(s, t, start, 0.04)
    few = refine_icp(s, t, start, 0.04, max_points=300)
    assert len(s.points) > 300
    assert np.abs(np.asarray(few.transformation) - T).max() < 0.01
    assert abs(few.fitness - every.fitness) < 0.02
    assert np.asarray(few.correspondence_set)[:, 0].max() >= 300  # indices into the whole source
    same = refine_icp(s, t, start, 0.04, max_points=len(s.points) + 1)
    np.testing.assert_array_equal(np.asarray(same.transformation), np.asarray(every.transformation))
    with pytest.raises(InvalidArgumentError, match="icp_points"):
        gf.RegistrationConfig(icp_points=0)
