"""Pose errors of a registration against a known ground truth, and the 3DMatch success rule.

All functions take NumPy arrays (anything :func:`numpy.asarray` accepts), validate
shapes and raise :class:`ValueError` on malformed input. Angles are reported in
degrees; translations are in the units of the input points.

* **RRE / RTE** (GeoTransformer, DGR): the geodesic rotation angle
  ``arccos((trace(R_est^T R_gt) - 1) / 2)`` in degrees and the Euclidean
  translation distance ``||t_est - t_gt||``.
* **Registration success** (DGR / GeoTransformer alternative to the 3DMatch
  ``gt.info`` RMSE test): ``RRE < 15 deg`` and ``RTE < 0.3 m``
  (:data:`SUCCESS_RRE_DEG`, :data:`SUCCESS_RTE`).

The benchmark metrics (DCP Euler errors, inlier ratio, feature-match recall, ADD-S) live
in the benchmark harness, ``graphite_bench.metrics``.
"""

from __future__ import annotations

import numpy as np

from .errors import check_transformation

__all__ = [
    "SUCCESS_RRE_DEG",
    "SUCCESS_RTE",
    "rotation_error_deg",
    "translation_error",
    "relative_pose_errors",
    "registration_success",
]

FloatOrArray = float | np.ndarray

#: 3DMatch's registration success rule: rotation error below 15 degrees ...
SUCCESS_RRE_DEG = 15.0
#: ... and translation error below 0.3 (metres on 3DMatch; in the clouds' units).
SUCCESS_RTE = 0.3


# --------------------------------------------------------------------------- helpers
def _as_float_array(x, name: str) -> np.ndarray:
    arr = np.asarray(x, dtype=np.float64)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or inf values")
    return arr


def _rotation_part(x, name: str) -> np.ndarray:
    """Return the rotation block of ``(..., 3, 3)`` or ``(..., 4, 4)`` input."""
    arr = _as_float_array(x, name)
    if arr.ndim < 2 or arr.shape[-2:] not in ((3, 3), (4, 4)):
        raise ValueError(
            f"{name} must have shape (3, 3), (4, 4), (B, 3, 3) or (B, 4, 4); got {arr.shape}"
        )
    if arr.ndim > 3:
        raise ValueError(f"{name} must have at most one batch dimension; got {arr.shape}")
    return arr[..., :3, :3]


def _translation_part(x, name: str) -> np.ndarray:
    """Return translations from ``(3,)``, ``(B, 3)``, ``(4, 4)`` or ``(B, 4, 4)`` input."""
    arr = _as_float_array(x, name)
    if arr.ndim >= 2 and arr.shape[-2:] == (4, 4):
        if arr.ndim > 3:
            raise ValueError(f"{name} must have at most one batch dimension; got {arr.shape}")
        return arr[..., :3, 3]
    if arr.ndim in (1, 2) and arr.shape[-1] == 3:
        return arr
    raise ValueError(
        f"{name} must have shape (3,), (B, 3), (4, 4) or (B, 4, 4); got {arr.shape}"
    )


def _check_same_shape(a: np.ndarray, b: np.ndarray, name_a: str, name_b: str) -> None:
    if a.shape != b.shape:
        raise ValueError(f"{name_a} and {name_b} must have the same shape; got {a.shape} and {b.shape}")


def _scalar_or_array(x: np.ndarray) -> FloatOrArray:
    return float(x) if np.ndim(x) == 0 else x


# --------------------------------------------------------------------------- pose errors
def rotation_error_deg(R_est, R_gt) -> FloatOrArray:
    """Geodesic rotation error (relative rotation error, RRE).

    ``RRE = arccos(clip((trace(R_est^T R_gt) - 1) / 2, -1, 1))`` in degrees.

    Args:
        R_est: Estimated rotation(s), shape ``(3, 3)`` or ``(B, 3, 3)``; homogeneous
            transforms ``(4, 4)`` / ``(B, 4, 4)`` are accepted and their rotation
            block is used.
        R_gt: Ground-truth rotation(s), same shape as ``R_est``.

    Returns:
        The angle in degrees in ``[0, 180]``: a float for unbatched input, an array
        of shape ``(B,)`` for batched input.

    Raises:
        ValueError: On malformed or mismatched shapes or non-finite values.
    """
    Re = _rotation_part(R_est, "R_est")
    Rg = _rotation_part(R_gt, "R_gt")
    _check_same_shape(Re, Rg, "R_est", "R_gt")
    # trace(Re^T Rg) = sum_ij Re_ij * Rg_ij
    trace = np.sum(Re * Rg, axis=(-2, -1))
    cos = np.clip((trace - 1.0) / 2.0, -1.0, 1.0)
    return _scalar_or_array(np.degrees(np.arccos(cos)))


def translation_error(t_est, t_gt) -> FloatOrArray:
    """Euclidean translation error (relative translation error, RTE).

    Args:
        t_est: Estimated translation(s), shape ``(3,)`` or ``(B, 3)``; homogeneous
            transforms ``(4, 4)`` / ``(B, 4, 4)`` are accepted and their
            translation column is used.
        t_gt: Ground-truth translation(s), same shape as ``t_est``.

    Returns:
        ``||t_est - t_gt||`` in input units: a float for unbatched input, an array
        of shape ``(B,)`` for batched input.

    Raises:
        ValueError: On malformed or mismatched shapes or non-finite values.
    """
    te = _translation_part(t_est, "t_est")
    tg = _translation_part(t_gt, "t_gt")
    _check_same_shape(te, tg, "t_est", "t_gt")
    return _scalar_or_array(np.linalg.norm(te - tg, axis=-1))


def relative_pose_errors(T_est, T_gt) -> tuple[FloatOrArray, FloatOrArray]:
    """Rotation and translation errors of homogeneous transforms.

    Args:
        T_est: Estimated transform(s), shape ``(4, 4)`` or ``(B, 4, 4)``.
        T_gt: Ground-truth transform(s), same shape as ``T_est``.

    Returns:
        ``(rre_deg, rte)``: geodesic rotation error in degrees and Euclidean
        translation error in input units (floats, or ``(B,)`` arrays if batched).

    Raises:
        ValueError: If the inputs are not (batched) 4x4 matrices of equal shape.
    """
    Te = check_transformation(T_est, "T_est", batched=None)
    Tg = check_transformation(T_gt, "T_gt", batched=None)
    _check_same_shape(Te, Tg, "T_est", "T_gt")
    return rotation_error_deg(Te, Tg), translation_error(Te, Tg)


# --------------------------------------------------------------------------- success rule
def registration_success(T_est, T_gt, rre_deg: float = SUCCESS_RRE_DEG, rte: float = SUCCESS_RTE) -> bool | np.ndarray:
    """Registration success test ``RRE < rre_deg and RTE < rte`` (DGR / GeoTransformer).

    This is the pose-error variant of registration recall, not the 3DMatch
    ``gt.info`` RMSE <= 0.2 m test; state which one a table uses. ``graphite demo``, the
    benchmark harness and the examples all decide success with this function.

    Args:
        T_est: Estimated transform(s), shape ``(4, 4)`` or ``(B, 4, 4)``.
        T_gt: Ground-truth transform(s), same shape as ``T_est``.
        rre_deg: Rotation threshold in degrees (strict).
        rte: Translation threshold in point units (strict; 0.3 m on 3DMatch).

    Returns:
        A bool for unbatched input, a boolean array of shape ``(B,)`` otherwise.

    Raises:
        ValueError: On malformed or mismatched shapes.
    """
    e_r, e_t = relative_pose_errors(T_est, T_gt)
    ok = np.logical_and(np.asarray(e_r) < rre_deg, np.asarray(e_t) < rte)
    return bool(ok) if ok.ndim == 0 else ok
