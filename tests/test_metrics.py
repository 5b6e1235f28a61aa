"""Tests for graphite_features.metrics: the pose errors and the success rule the SDK keeps
(the benchmark metrics are tested in tests/test_bench_metrics.py)."""

import numpy as np
import pytest
from conftest import homogeneous, rz
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

import graphite_features as gf
from graphite_features.assessment import as_transformation
from graphite_features.errors import InvalidArgumentError, check_transformation
from graphite_features.metrics import (
    SUCCESS_RRE_DEG,
    SUCCESS_RTE,
    registration_success,
    relative_pose_errors,
    rotation_error_deg,
    translation_error,
)


# --------------------------------------------------------------------------- RRE / RTE
def test_identity_gives_zero_errors():
    I3, I4 = np.eye(3), np.eye(4)
    assert rotation_error_deg(I3, I3) == 0.0
    assert rotation_error_deg(I4, I4) == 0.0
    assert translation_error(np.zeros(3), np.zeros(3)) == 0.0
    assert relative_pose_errors(I4, I4) == (0.0, 0.0)


def test_ten_degrees_about_z():
    assert rotation_error_deg(rz(10.0), np.eye(3)) == pytest.approx(10.0, abs=1e-9)
    assert rotation_error_deg(np.eye(3), rz(10.0)) == pytest.approx(10.0, abs=1e-9)
    # composed with a common rotation the relative angle is unchanged
    Q = Rotation.from_euler("xyz", [20, -35, 50], degrees=True).as_matrix()
    assert rotation_error_deg(Q @ rz(10.0), Q) == pytest.approx(10.0, abs=1e-9)
    rre, rte = relative_pose_errors(homogeneous(rz(10.0), [1.0, 2.0, 2.0]), np.eye(4))
    assert rre == pytest.approx(10.0, abs=1e-9)
    assert rte == pytest.approx(3.0)


def test_rotation_error_is_clipped_and_handles_180():
    # a matrix whose trace slightly exceeds 3 must give 0, not NaN
    assert rotation_error_deg(np.eye(3) * (1 + 1e-12), np.eye(3)) == 0.0
    assert rotation_error_deg(rz(180.0), np.eye(3)) == pytest.approx(180.0, abs=1e-6)


def test_batched_errors():
    R_est = np.stack([rz(a) for a in (0.0, 10.0, 90.0)])
    rre = rotation_error_deg(R_est, np.stack([np.eye(3)] * 3))
    assert rre.shape == (3,)
    np.testing.assert_allclose(rre, [0.0, 10.0, 90.0], atol=1e-9)
    te = translation_error(np.array([[0, 0, 0], [3, 4, 0]]), np.zeros((2, 3)))
    np.testing.assert_allclose(te, [0.0, 5.0])


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(0, 2**31 - 1))
def test_rre_matches_scipy_relative_angle(seed_a, seed_b):
    Ra = Rotation.random(random_state=seed_a)
    Rb = Rotation.random(random_state=seed_b)
    expected = np.degrees((Ra.inv() * Rb).magnitude())
    got = rotation_error_deg(Ra.as_matrix(), Rb.as_matrix())
    assert got == pytest.approx(expected, abs=1e-5)
    assert got == pytest.approx(rotation_error_deg(Rb.as_matrix(), Ra.as_matrix()), abs=1e-9)


# --------------------------------------------------------------------------- success rule
def test_registration_success():
    T_gt = np.eye(4)
    assert registration_success(homogeneous(rz(14.0), [0.29, 0, 0]), T_gt) is True
    assert registration_success(homogeneous(rz(16.0), [0.0, 0, 0]), T_gt) is False
    assert registration_success(homogeneous(rz(1.0), [0.0, 0.31, 0]), T_gt) is False
    batch = np.stack([homogeneous(rz(1.0)), homogeneous(rz(20.0))])
    np.testing.assert_array_equal(registration_success(batch, np.stack([T_gt] * 2)), [True, False])


# --------------------------------------------------------------------------- validation
@pytest.mark.parametrize(
    "fn, args",
    [
        (rotation_error_deg, (np.eye(3), np.stack([np.eye(3)] * 2))),
        (rotation_error_deg, (np.zeros((1, 2, 3, 3)), np.zeros((1, 2, 3, 3)))),
        (rotation_error_deg, (np.eye(2), np.eye(2))),
        (rotation_error_deg, (np.zeros(3), np.zeros(3))),
        (translation_error, (np.zeros(3), np.zeros(2))),
        (translation_error, (np.zeros(4), np.zeros(4))),
        (relative_pose_errors, (np.eye(3), np.eye(3))),
        (relative_pose_errors, (np.eye(4), np.stack([np.eye(4)] * 2))),
        (registration_success, (np.eye(3), np.eye(3))),
        (relative_pose_errors, (np.full((4, 4), np.nan), np.eye(4))),
    ],
)
def test_shape_errors_raise_value_error(fn, args):
    with pytest.raises(ValueError):
        fn(*args)


def test_non_finite_input_raises():
    bad = np.eye(3)
    bad[0, 0] = np.nan
    with pytest.raises(ValueError):
        rotation_error_deg(bad, np.eye(3))


def test_pose_errors_take_a_registration_result():
    class Result:
        transformation = homogeneous(rz(10.0), [0.0, 0.0, 0.2])

    rre, rte = relative_pose_errors(Result(), np.eye(4))
    assert rre == pytest.approx(10.0, abs=1e-9) and rte == pytest.approx(0.2)
    assert registration_success(Result(), np.eye(4)) is True


def test_the_success_rule_is_15_degrees_and_0_3():
    assert (SUCCESS_RRE_DEG, SUCCESS_RTE) == (15.0, 0.3)
    assert registration_success(homogeneous(rz(14.99)), np.eye(4)) and not registration_success(homogeneous(rz(15.01)), np.eye(4))
    assert registration_success(homogeneous(t=[0.299, 0, 0]), np.eye(4)) and not registration_success(homogeneous(t=[0.3, 0, 0]), np.eye(4))


# --------------------------------------------------------------------------- the one 4x4 check
def test_check_transformation():
    T = homogeneous(rz(5.0), [1.0, 2.0, 3.0])
    out = check_transformation(T.tolist())
    assert out.dtype == np.float64 and out.shape == (4, 4) and np.array_equal(out, T)
    out[0, 0] = 7.0
    assert T[0, 0] != 7.0  # a copy

    class Result:
        transformation = T

    assert np.array_equal(check_transformation(Result()), T)
    stack = np.stack([T, T])
    assert check_transformation(stack, batched=True).shape == (2, 4, 4)
    assert check_transformation(stack, batched=None).shape == (2, 4, 4)
    assert check_transformation(T, batched=None).shape == (4, 4)
    for value, batched, match in [(np.eye(3), False, "T must be a \\(4, 4\\) matrix"), (stack, False, "shape"),
                                  (T, True, "B, 4, 4"), (np.zeros((0, 4, 4)), True, "B >= 1"),
                                  (np.eye(3), None, "shape"), (np.full((4, 4), np.inf), False, "NaN or inf"),
                                  ("abc", False, "str"), ([[1, 2], [3]], False, "list")]:
        with pytest.raises(InvalidArgumentError, match=match):
            check_transformation(value, "T", batched=batched)


def test_every_4x4_check_is_the_one_helper():
    bad = np.eye(3)
    for call in (lambda: as_transformation(bad), lambda: relative_pose_errors(bad, bad),
                 lambda: gf.assess_registration(np.zeros((10, 3)), np.zeros((10, 3)), bad, 0.1)):
        with pytest.raises(InvalidArgumentError, match="must be a \\(4, 4\\) matrix|must have shape \\(4, 4\\) or"):
            call()
