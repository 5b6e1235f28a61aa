"""Tests for graphite_bench.metrics: DCP Euler errors, inlier ratio, feature-match recall, ADD-S
(moved from graphite_features.metrics; the SDK's pose errors are tested in tests/test_metrics.py)."""

import numpy as np
import pytest
from conftest import homogeneous, rz, zyx

from graphite_bench.metrics import (
    euler_errors,
    feature_match_recall,
    inlier_ratio,
    summarize_object_registration,
    symmetric_alignment_error,
    translation_errors,
)
from graphite_features.metrics import rotation_error_deg


# --------------------------------------------------------------------------- identity
def test_identity_gives_zero_errors():
    I3, I4 = np.eye(3), np.eye(4)
    R = np.stack([I3] * 4)
    assert euler_errors(R, R) == {"mse": 0.0, "rmse": 0.0, "mae": 0.0}
    assert translation_errors(np.zeros((4, 3)), np.zeros((4, 3))) == {"mse": 0.0, "rmse": 0.0, "mae": 0.0}
    s = summarize_object_registration(np.stack([I4] * 3), np.stack([I4] * 3))
    assert s["rot_rmse"] == 0.0 and s["trans_rmse"] == 0.0
    assert s["success_rate"] == 1.0 and s["median_rre"] == 0.0 and s["num_pairs"] == 3


# --------------------------------------------------------------------------- DCP metrics
def test_euler_errors_match_hand_computation():
    # sample 1: errors (z, y, x) = (1, -2, 3) deg; sample 2: (0, 0, 4) deg
    R_gt = np.stack([zyx(10, 20, 30), zyx(5, 15, 25)])
    R_est = np.stack([zyx(11, 18, 33), zyx(5, 15, 29)])
    diffs = np.array([1, -2, 3, 0, 0, 4], dtype=float)
    out = euler_errors(R_est, R_gt)
    assert out["mse"] == pytest.approx(np.mean(diffs**2))  # 30 / 6 = 5
    assert out["mse"] == pytest.approx(5.0)
    assert out["rmse"] == pytest.approx(np.sqrt(5.0))
    assert out["mae"] == pytest.approx(10.0 / 6.0)
    # DCP compares against the sampled angles directly: same numbers
    out2 = euler_errors(R_est, euler_gt_deg=[[10, 20, 30], [5, 15, 25]])
    for k in out:
        assert out2[k] == pytest.approx(out[k])


def test_euler_errors_are_not_wrapped():
    # 179 vs -179 deg about z: geodesically 2 deg apart, DCP's Euler metric says 358
    out = euler_errors(zyx(179, 0, 0)[None], zyx(-179, 0, 0)[None])
    assert out["mae"] == pytest.approx(358.0 / 3.0)
    assert rotation_error_deg(zyx(179, 0, 0), zyx(-179, 0, 0)) == pytest.approx(2.0)


def test_translation_errors_hand_computation():
    t_gt = np.zeros((2, 3))
    t_est = np.array([[0.1, -0.2, 0.0], [0.0, 0.0, 0.3]])
    out = translation_errors(t_est, t_gt)
    assert out["mse"] == pytest.approx((0.01 + 0.04 + 0.09) / 6)
    assert out["rmse"] == pytest.approx(np.sqrt((0.01 + 0.04 + 0.09) / 6))
    assert out["mae"] == pytest.approx(0.6 / 6)


def test_summarize_object_registration_success_rate():
    T_gt = np.stack([np.eye(4)] * 4)
    T_est = np.stack([homogeneous(rz(a), [0.0, 0.0, 0.1 * i]) for i, a in enumerate((0.0, 2.0, 4.9, 6.0))])
    s = summarize_object_registration(T_est, T_gt)
    assert s["success_rate"] == pytest.approx(0.75)
    assert s["median_rre"] == pytest.approx((2.0 + 4.9) / 2)
    assert s["mean_rte"] == pytest.approx(0.15)
    assert s["rot_mse"] == pytest.approx(np.mean(np.array([0, 0, 0, 2, 0, 0, 4.9, 0, 0, 6, 0, 0]) ** 2))
    assert s["trans_mae"] == pytest.approx(0.6 / 12)
    assert summarize_object_registration(T_est, T_gt, success_deg=10)["success_rate"] == 1.0
    strict = summarize_object_registration(T_est, T_gt, success_deg=10, success_trans=0.15)
    assert strict["success_rate"] == pytest.approx(0.5)


# --------------------------------------------------------------------------- scan metrics
def test_inlier_ratio_with_known_outliers():
    rng = np.random.default_rng(0)
    src = rng.uniform(-1, 1, size=(100, 3))
    T = homogeneous(rz(30.0), [0.5, -0.2, 1.0])
    tgt = src @ T[:3, :3].T + T[:3, 3]
    tgt[:70] += rng.normal(scale=0.01, size=(70, 3))  # inliers: small noise
    direction = rng.normal(size=(30, 3))
    tgt[70:] += 0.5 * direction / np.linalg.norm(direction, axis=1, keepdims=True)  # outliers
    assert inlier_ratio(src, tgt, T, tau1=0.1) == pytest.approx(0.70)
    assert inlier_ratio(src, tgt, T, tau1=1.0) == pytest.approx(1.0)
    # with the wrong pose nothing matches
    assert inlier_ratio(src, tgt, np.eye(4), tau1=0.1) < 0.1
    assert inlier_ratio(np.zeros((0, 3)), np.zeros((0, 3)), T) == 0.0


def test_inlier_ratio_threshold_is_strict():
    src = np.zeros((2, 3))
    tgt = np.array([[0.1, 0.0, 0.0], [0.05, 0.0, 0.0]])
    assert inlier_ratio(src, tgt, np.eye(4), tau1=0.1) == pytest.approx(0.5)


def test_feature_match_recall():
    assert feature_match_recall([0.04, 0.05, 0.5, 0.0]) == pytest.approx(0.5)  # >= tau2 passes
    assert feature_match_recall(np.array([0.2, 0.3]), tau2=0.25) == pytest.approx(0.5)
    with pytest.raises(ValueError):
        feature_match_recall([])
    with pytest.raises(ValueError):
        feature_match_recall([1.5])


# --------------------------------------------------------------------------- validation
@pytest.mark.parametrize(
    "fn, args",
    [
        (euler_errors, (np.eye(3), np.eye(3))),
        (euler_errors, (np.stack([np.eye(3)] * 2), np.stack([np.eye(3)] * 3))),
        (euler_errors, (np.stack([np.eye(3)] * 2),)),
        (translation_errors, (np.zeros(3), np.zeros(3))),
        (translation_errors, (np.zeros((2, 3)), np.zeros((3, 3)))),
        (summarize_object_registration, (np.eye(4), np.eye(4))),
        (summarize_object_registration, (np.zeros((0, 4, 4)), np.zeros((0, 4, 4)))),
        (inlier_ratio, (np.zeros((5, 3)), np.zeros((4, 3)), np.eye(4))),
        (inlier_ratio, (np.zeros((5, 2)), np.zeros((5, 2)), np.eye(4))),
        (inlier_ratio, (np.zeros((5, 3)), np.zeros((5, 3)), np.eye(3))),
        (feature_match_recall, (np.zeros((2, 2)),)),
    ],
)
def test_shape_errors_raise_value_error(fn, args):
    with pytest.raises(ValueError):
        fn(*args)


def test_non_finite_input_raises():
    with pytest.raises(ValueError):
        inlier_ratio(np.full((2, 3), np.inf), np.zeros((2, 3)), np.eye(4))


# --------------------------------------------------------------------------- ADD-S
def test_symmetric_alignment_error():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-1, 1, size=(200, 3))
    T = homogeneous(rz(30.0), [0.1, 0.2, 0.3])
    assert symmetric_alignment_error(pts, T, T) == 0.0
    shifted = homogeneous(rz(30.0), [0.1, 0.2, 0.35])
    assert 0.0 < symmetric_alignment_error(pts, shifted, T) <= 0.05 + 1e-12
    # a sphere's points rotated about its centre lie on themselves: ADD-S near 0, rotation error 90 deg
    sphere = rng.normal(size=(4000, 3))
    sphere /= np.linalg.norm(sphere, axis=1, keepdims=True)
    assert symmetric_alignment_error(sphere, homogeneous(rz(90.0)), np.eye(4)) < 0.06
    with pytest.raises(ValueError):
        symmetric_alignment_error(pts, np.eye(3), T)
