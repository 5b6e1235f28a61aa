"""The consensus estimator: the few consistent candidates win (where RANSAC with the same budget does
not), rows past the pool and prior poses count, the sensors' free space turns down a pose that moves
walls into the room, and bad input is refused."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from graphite_features import RegistrationConfig, consensus
from graphite_features.consensus import FreeSpace, consensus_pose
from graphite_features.errors import InvalidArgumentError
from graphite_features.pipeline import (
    RegistrationFailed,
    candidate_correspondences,
    match_support,
    solve_consensus,
    solve_ransac,
)


def _pose(rotation_deg=(20.0, -10.0, 35.0), translation=(0.4, -0.3, 0.2)) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_euler("zyx", rotation_deg, degrees=True).as_matrix()
    pose[:3, 3] = translation
    return pose


def _move(pose, points):
    return points @ pose[:3, :3].T + pose[:3, 3]


def _errors(a, b):
    angle = np.degrees(np.arccos(np.clip((np.trace(a[:3, :3].T @ b[:3, :3]) - 1) / 2, -1, 1)))
    return angle, np.linalg.norm(a[:3, 3] - b[:3, 3])


def _room(count=6000, seed=0):
    """Points on the six inner faces of a 4 x 4 x 3 m room around the origin (a sensor there sees them all)."""
    rng = np.random.default_rng(seed)
    lo, hi = np.array([-2.0, -2.0, -1.0]), np.array([2.0, 2.0, 2.0])
    points = rng.uniform(lo, hi, (count, 3))
    axis, side = rng.integers(0, 3, count), rng.integers(0, 2, count)
    points[np.arange(count), axis] = np.where(side == 1, hi[axis], lo[axis])
    return points


def test_forty_consistent_candidates_among_three_thousand_give_the_pose():
    rng = np.random.default_rng(0)
    pose = _pose()
    src = rng.uniform(0.0, 3.0, (3000, 3))
    tgt = rng.uniform(-1.0, 4.0, (3000, 3))
    inlier = rng.choice(3000, 40, replace=False)
    tgt[inlier] = _move(pose, src[inlier]) + rng.normal(0.0, 0.01, (40, 3))
    result = consensus_pose(src, tgt, 0.1)
    angle, shift = _errors(result.transformation, pose)
    assert angle < 1.0 and shift < 0.02
    assert result.inliers[inlier].all() and result.support == result.inliers.sum() < 50


def test_rows_past_the_pool_are_counted_and_a_prior_pose_competes(monkeypatch):
    """The true matches lie past the pool, so no hypothesis comes from them: the prior, counted on every row, wins."""
    monkeypatch.setattr(consensus, "MAX_POOL", 200)
    rng = np.random.default_rng(1)
    pose = _pose()
    src = rng.uniform(0.0, 3.0, (400, 3))
    tgt = rng.uniform(-1.0, 4.0, (400, 3))
    tgt[250:300] = _move(pose, src[250:300])
    without = consensus_pose(src, tgt, 0.1)
    assert without.support < 10
    found = consensus_pose(src, tgt, 0.1, priors=pose[None])
    assert found.inliers[250:300].all() and found.support == 50
    np.testing.assert_allclose(found.transformation, pose, atol=1e-9)


def test_free_space_tells_the_right_pose_from_one_that_moves_walls_into_the_room():
    """A room turned by 30 deg and lifted by 0.3 m pokes its walls and floor into the space the other sensor saw."""
    room = _room()
    sensor_t = np.array([0.5, 0.0, 0.0])
    truth = np.eye(4)
    truth[:3, 3] = -sensor_t  # the target is the same room in a frame with its sensor at the origin
    wrong = truth @ _pose((30.0, 0.0, 0.0), (0.0, 0.0, 0.3))
    space = FreeSpace(room, np.zeros(3), _move(truth, _room(seed=1)), np.zeros(3), cell=0.2, margin=0.1)
    assert space.violation(truth) < 0.02
    assert space.violation(wrong) > 0.2


def test_the_free_space_check_passes_over_the_better_supported_wrong_pose():
    """Fifty candidates agree on a pose that turns the room by 30 deg and lifts it, thirty on the right one:
    by count the wrong pose wins; the free space it violates turns it down."""
    rng = np.random.default_rng(2)
    source, target_world = _room(seed=3), _room(seed=4)
    truth = np.eye(4)
    truth[:3, 3] = (-0.5, 0.0, 0.0)
    wrong = truth @ _pose((30.0, 0.0, 0.0), (0.0, 0.0, 0.3))
    target = _move(truth, target_world)
    rows = rng.choice(len(source), 380, replace=False)
    src = source[rows]
    tgt = target[rng.choice(len(target), 380, replace=False)]  # outliers: unrelated points
    tgt[:30] = _move(truth, src[:30])
    tgt[30:80] = _move(wrong, src[30:80])
    by_count = consensus_pose(src, tgt, 0.1)
    assert _errors(by_count.transformation, wrong)[1] < 0.05
    checked = consensus_pose(src, tgt, 0.1, free_space=FreeSpace(source, np.zeros(3), target, np.zeros(3), cell=0.2, margin=0.1))
    assert _errors(checked.transformation, truth)[1] < 0.05 and checked.support >= 30


def test_the_pipeline_stages_map_indices_count_support_and_refuse_too_few():
    rng = np.random.default_rng(3)
    desc_s, desc_t = rng.normal(size=(30, 8)), rng.normal(size=(40, 8))
    idx_s, idx_t = rng.choice(500, 30, replace=False), rng.choice(600, 40, replace=False)
    corres = candidate_correspondences(desc_s, idx_s, desc_t, idx_t, k=2)
    assert corres.dtype == np.int32 and set(corres[:, 0]) <= set(idx_s) and set(corres[:, 1]) <= set(idx_t)
    pose = _pose()
    src = rng.uniform(0, 3, (10, 3))
    tgt = _move(pose, src)
    tgt[7:] += 1.0
    pairs = np.stack([np.arange(10), np.arange(10)], axis=1)
    assert match_support(src, tgt, pairs, pose, 0.1) == 7
    with pytest.raises(RegistrationFailed, match="2 correspondences"):
        solve_consensus(src, tgt, pairs[:2], 0.1)
    with pytest.raises(RegistrationFailed, match="descriptors"):
        candidate_correspondences(desc_s[:2], idx_s[:2], desc_t, idx_t)


def _heavy_outlier_case(seed=5, count=1500, inliers=45):
    """A 3 m cloud, its moved copy, and ``count`` correspondences of which ``inliers`` (3 %) are right."""
    rng = np.random.default_rng(seed)
    pose = _pose((40.0, 15.0, -25.0), (0.8, -0.4, 0.3))
    source = rng.uniform(0.0, 3.0, (4000, 3))
    target = _move(pose, source) + rng.normal(0.0, 0.005, source.shape)
    rows = np.stack([rng.choice(len(source), count, replace=False), rng.integers(0, len(target), count)], axis=1)
    right = rng.choice(count, inliers, replace=False)
    rows[right, 1] = rows[right, 0]
    return source, target, rows, pose


def test_the_stage_recovers_the_pose_from_three_percent_right_matches_where_ransac_with_its_budget_does_not():
    """Same matches, same distance; RANSAC may draw as many hypotheses as the stage grows (a fifth of the pool)."""
    source, target, rows, pose = _heavy_outlier_case()
    found = solve_consensus(source, target, rows, 0.1)
    angle, shift = _errors(found.transformation, pose)
    assert angle < 1.0 and shift < 0.02 and found.support >= 45
    budget = int(min(len(rows), consensus.MAX_POOL) * consensus.SEED_RATIO)
    ransac = solve_ransac(source, target, rows, 0.1, config=RegistrationConfig(max_iteration=budget))
    ransac_angle, ransac_shift = _errors(np.asarray(ransac.transformation), pose)
    assert ransac_angle >= angle and ransac_shift >= shift
    assert not (ransac_angle < 15.0 and ransac_shift < 0.3)  # a failure by the benchmark's rule


@pytest.mark.parametrize("call, message", [
    (lambda s, t, r: solve_consensus(s, t, r[:, 0], 0.1), r"correspondences must be \(K, 2\) integer"),
    (lambda s, t, r: solve_consensus(s, t, r.astype(float), 0.1), r"correspondences must be \(K, 2\) integer"),
    (lambda s, t, r: solve_consensus(s, t, r + len(s), 0.1), "index past the clouds"),
    (lambda s, t, r: solve_consensus(s, t, -r, 0.1), "index past the clouds"),
    (lambda s, t, r: solve_consensus(s, t, r, 0.0), "distance"),
    (lambda s, t, r: solve_consensus(s, t, r, 0.1, viewpoints=(0.0, 0.0, 0.0)), "viewpoints must be a pair"),
    (lambda s, t, r: solve_consensus(s, t, r, 0.1, viewpoints=((0, 0), None)), r"viewpoints\[0\]"),
    (lambda s, t, r: solve_consensus(s, t, r, 0.1, priors=np.eye(3)[None]), "priors"),
    (lambda s, t, r: consensus_pose(s[:10], t[:9], 0.1), r"\(K, 3\) with K >= 3"),
    (lambda s, t, r: consensus_pose(s[:2], t[:2], 0.1), r"\(K, 3\) with K >= 3"),
    (lambda s, t, r: consensus_pose(np.full((5, 3), np.nan), t[:5], 0.1), "NaN or inf"),
    (lambda s, t, r: consensus_pose(s[:10], t[:10], -1.0), "distance"),
    (lambda s, t, r: FreeSpace(s[:, :2], np.zeros(3), t, np.zeros(3), cell=0.1, margin=0.1), "source must be"),
    (lambda s, t, r: FreeSpace(s, np.zeros(2), t, np.zeros(3), cell=0.1, margin=0.1), "source_sensor"),
    (lambda s, t, r: FreeSpace(s, np.zeros(3), t, np.zeros(3), cell=0.0, margin=0.1), "cell"),
    (lambda s, t, r: match_support(s, t, r, np.eye(3), 0.1), "transformation"),
    (lambda s, t, r: match_support(s, t, r[:, :1], np.eye(4), 0.1), "correspondences must be"),
    (lambda s, t, r: candidate_correspondences(np.ones((5, 4)), np.arange(4), np.ones((5, 4)), np.arange(5)),
     "source_indices must be one integer index per descriptor"),
    (lambda s, t, r: candidate_correspondences(np.ones((5, 4)), np.arange(5), np.ones((5, 4)), np.arange(5), k=0), "k must be"),
])
def test_the_stage_refuses_bad_input(call, message):
    source, target, rows, _ = _heavy_outlier_case(count=50, inliers=10)
    with pytest.raises(InvalidArgumentError, match=message):
        call(source, target, rows)
