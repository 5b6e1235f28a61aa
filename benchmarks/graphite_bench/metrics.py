"""Benchmark metrics: DCP Euler errors, inlier ratio, feature-match recall, ADD-S.

The harness's figures for tables (moved here from ``graphite_features.metrics``, which keeps the
pose errors users call: :func:`~graphite_features.metrics.relative_pose_errors`,
:func:`~graphite_features.metrics.rotation_error_deg`,
:func:`~graphite_features.metrics.translation_error` and the 3DMatch success rule
:func:`~graphite_features.metrics.registration_success`, which these reuse).

All functions take NumPy arrays (anything :func:`numpy.asarray` accepts), validate shapes and
raise :class:`ValueError` on malformed input. Angles are in degrees; translations and distances
in the units of the input points (metres for 3DMatch, unit-sphere units for the object protocol).

Conventions:

* **DCP Euler metrics** (``WangYueFt/dcp`` ``main.py`` ``test()``): MSE, RMSE and
  MAE between ``Rotation.from_matrix(R).as_euler('zyx', degrees=True)`` of the
  estimate and the ground-truth angles, *not* wrapped, averaged over the three
  components and all samples; the same statistics for translation vectors.
* **Inlier ratio / feature-match recall** (FCGF, Predator): a correspondence is
  an inlier when ``||T_gt(src) - tgt|| < tau1`` (0.1 m); a pair passes when its
  inlier ratio is ``>= tau2`` (0.05); FMR is the fraction of passing pairs.
* **ADD-S**: mean distance from each point moved by the estimate to the nearest point moved by
  the ground truth (symmetric objects).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from graphite_features.errors import check_transformation
from graphite_features.metrics import _as_float_array, _check_same_shape, rotation_error_deg, translation_error

__all__ = [
    "euler_errors",
    "translation_errors",
    "summarize_object_registration",
    "inlier_ratio",
    "feature_match_recall",
    "symmetric_alignment_error",
]


# --------------------------------------------------------------------------- helpers
def _points(x, name: str) -> np.ndarray:
    arr = _as_float_array(x, name)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3); got {arr.shape}")
    return arr


def _error_stats(diff: np.ndarray) -> dict[str, float]:
    mse = float(np.mean(diff**2))
    return {"mse": mse, "rmse": float(np.sqrt(mse)), "mae": float(np.mean(np.abs(diff)))}


# --------------------------------------------------------------------------- DCP metrics
def _batched_rotations(x, name: str) -> np.ndarray:
    arr = _as_float_array(x, name)
    if arr.ndim != 3 or arr.shape[1:] != (3, 3) or arr.shape[0] == 0:
        raise ValueError(f"{name} must have shape (B, 3, 3) with B >= 1; got {arr.shape}")
    return arr


def _matrix_to_euler_zyx_deg(R: np.ndarray) -> np.ndarray:
    return Rotation.from_matrix(R).as_euler("zyx", degrees=True)


def euler_errors(R_est, R_gt=None, *, euler_gt_deg=None) -> dict[str, float]:
    """DCP-style Euler-angle errors (MSE / RMSE / MAE in degrees).

    Both rotations are converted with
    ``Rotation.from_matrix(R).as_euler('zyx', degrees=True)``; the component-wise
    differences are **not** wrapped and are averaged over the 3 components and
    all ``B`` samples, exactly as DCP ``main.py`` ``test()``. DCP compares against
    the sampled angles ``[anglez, angley, anglex]``; pass those as
    ``euler_gt_deg`` to reproduce that literally. For DCP poses (each angle in
    ``[0, 45]`` deg) ``as_euler`` of the ground-truth matrix returns the sampled
    angles, so both routes agree up to floating-point error.

    Args:
        R_est: Estimated rotations, shape ``(B, 3, 3)``.
        R_gt: Ground-truth rotations, shape ``(B, 3, 3)``. Ignored when
            ``euler_gt_deg`` is given; one of the two is required.
        euler_gt_deg: Optional ground-truth angles in degrees, shape ``(B, 3)``,
            ordered ``(z, y, x)`` to match ``as_euler('zyx')``.

    Returns:
        Dict with keys ``"mse"`` (deg^2), ``"rmse"`` (deg) and ``"mae"`` (deg).

    Raises:
        ValueError: On malformed or mismatched shapes or missing ground truth.
    """
    Re = _batched_rotations(R_est, "R_est")
    if euler_gt_deg is not None:
        eg = _as_float_array(euler_gt_deg, "euler_gt_deg")
        if eg.shape != (Re.shape[0], 3):
            raise ValueError(f"euler_gt_deg must have shape ({Re.shape[0]}, 3); got {eg.shape}")
    elif R_gt is not None:
        Rg = _batched_rotations(R_gt, "R_gt")
        _check_same_shape(Re, Rg, "R_est", "R_gt")
        eg = _matrix_to_euler_zyx_deg(Rg)
    else:
        raise ValueError("either R_gt or euler_gt_deg must be given")
    return _error_stats(_matrix_to_euler_zyx_deg(Re) - eg)


def translation_errors(t_est, t_gt) -> dict[str, float]:
    """DCP-style translation errors (MSE / RMSE / MAE).

    Args:
        t_est: Estimated translations, shape ``(B, 3)``.
        t_gt: Ground-truth translations, shape ``(B, 3)``.

    Returns:
        Dict with keys ``"mse"`` (units^2), ``"rmse"`` and ``"mae"`` (units),
        averaged over the 3 components and all ``B`` samples.

    Raises:
        ValueError: On malformed or mismatched shapes.
    """
    te = _as_float_array(t_est, "t_est")
    tg = _as_float_array(t_gt, "t_gt")
    for arr, name in ((te, "t_est"), (tg, "t_gt")):
        if arr.ndim != 2 or arr.shape[1] != 3 or arr.shape[0] == 0:
            raise ValueError(f"{name} must have shape (B, 3) with B >= 1; got {arr.shape}")
    _check_same_shape(te, tg, "t_est", "t_gt")
    return _error_stats(te - tg)


def summarize_object_registration(
    T_est,
    T_gt,
    success_deg: float = 5.0,
    *,
    success_trans: float | None = None,
    euler_gt_deg=None,
) -> dict[str, float]:
    """Summary of an object-registration run (DCP table metrics plus RRE/RTE).

    Args:
        T_est: Estimated source-to-target transforms, shape ``(B, 4, 4)``.
        T_gt: Ground-truth source-to-target transforms, shape ``(B, 4, 4)``.
        success_deg: A pair succeeds when its geodesic rotation error is strictly
            below this many degrees.
        success_trans: Optional additional translation threshold (strict); when
            ``None`` (default) success is decided by rotation only.
        euler_gt_deg: Optional sampled ground-truth angles ``(B, 3)`` in degrees,
            ``(z, y, x)`` order, forwarded to :func:`euler_errors`.

    Returns:
        Dict with ``rot_mse``, ``rot_rmse``, ``rot_mae`` (Euler, degrees),
        ``trans_mse``, ``trans_rmse``, ``trans_mae`` (units), ``success_rate`` in
        ``[0, 1]``, ``median_rre`` / ``mean_rre`` (degrees), ``median_rte`` /
        ``mean_rte`` (units) and ``num_pairs``.

    Raises:
        ValueError: On malformed or mismatched shapes.
    """
    Te = check_transformation(T_est, "T_est", batched=True)
    Tg = check_transformation(T_gt, "T_gt", batched=True)
    _check_same_shape(Te, Tg, "T_est", "T_gt")
    rot = euler_errors(Te[:, :3, :3], Tg[:, :3, :3], euler_gt_deg=euler_gt_deg)
    trans = translation_errors(Te[:, :3, 3], Tg[:, :3, 3])
    rre = np.atleast_1d(rotation_error_deg(Te, Tg))
    rte = np.atleast_1d(translation_error(Te, Tg))
    ok = rre < success_deg
    if success_trans is not None:
        ok &= rte < success_trans
    return {
        "rot_mse": rot["mse"],
        "rot_rmse": rot["rmse"],
        "rot_mae": rot["mae"],
        "trans_mse": trans["mse"],
        "trans_rmse": trans["rmse"],
        "trans_mae": trans["mae"],
        "success_rate": float(np.mean(ok)),
        "median_rre": float(np.median(rre)),
        "mean_rre": float(np.mean(rre)),
        "median_rte": float(np.median(rte)),
        "mean_rte": float(np.mean(rte)),
        "num_pairs": int(Te.shape[0]),
    }


# --------------------------------------------------------------------------- scan metrics
def inlier_ratio(src_pts, tgt_pts, T_gt, tau1: float = 0.1) -> float:
    """Fraction of putative correspondences that are inliers under the GT pose.

    Correspondence ``i`` pairs ``src_pts[i]`` with ``tgt_pts[i]`` (e.g. 1-NN
    descriptor matches); it is an inlier when
    ``||R_gt @ src_pts[i] + t_gt - tgt_pts[i]|| < tau1``.

    Args:
        src_pts: Matched source points, shape ``(S, 3)``.
        tgt_pts: Matched target points, shape ``(S, 3)``, row-aligned with
            ``src_pts``.
        T_gt: Ground-truth transform mapping source into the target frame,
            shape ``(4, 4)``.
        tau1: Inlier distance threshold in point units (0.1 m on 3DMatch).

    Returns:
        Inlier ratio in ``[0, 1]``; ``0.0`` when there are no correspondences
        (a pair without matches counts as failed).

    Raises:
        ValueError: On malformed or mismatched shapes or a non-positive ``tau1``.
    """
    src = _points(src_pts, "src_pts")
    tgt = _points(tgt_pts, "tgt_pts")
    _check_same_shape(src, tgt, "src_pts", "tgt_pts")
    T = check_transformation(T_gt, "T_gt")
    if not tau1 > 0:
        raise ValueError(f"tau1 must be positive; got {tau1}")
    if src.shape[0] == 0:
        return 0.0
    moved = src @ T[:3, :3].T + T[:3, 3]
    dist = np.linalg.norm(moved - tgt, axis=1)
    return float(np.mean(dist < tau1))


def feature_match_recall(inlier_ratios: Sequence[float], tau2: float = 0.05) -> float:
    """Feature-match recall (FMR) over a set of pairs.

    A pair passes when its inlier ratio is ``>= tau2`` (FCGF
    ``benchmark_3dmatch.py``); FMR is the fraction of passing pairs. The
    benchmark reports it per scene and then averages the scenes; call this once
    per scene for that.

    Args:
        inlier_ratios: Per-pair inlier ratios, shape ``(P,)`` with ``P >= 1``.
        tau2: Inlier-ratio threshold (0.05 on 3DMatch).

    Returns:
        FMR in ``[0, 1]``.

    Raises:
        ValueError: If ``inlier_ratios`` is empty, not 1-D, or outside ``[0, 1]``.
    """
    ir = _as_float_array(inlier_ratios, "inlier_ratios")
    if ir.ndim != 1 or ir.shape[0] == 0:
        raise ValueError(f"inlier_ratios must be a non-empty 1-D sequence; got shape {ir.shape}")
    if np.any(ir < 0) or np.any(ir > 1):
        raise ValueError("inlier_ratios must lie in [0, 1]")
    return float(np.mean(ir >= tau2))


def symmetric_alignment_error(points, T_est, T_gt) -> float:
    """ADD-S: mean distance from each point moved by ``T_est`` to the nearest point moved by ``T_gt``.

    Unlike rotation errors it is near 0 for any pose that lays the shape onto itself, so it judges
    registrations of symmetric objects (cylinders, capsules, boxes) by their geometry.

    Args:
        points: (N, 3) source points; T_est, T_gt: (4, 4).

    Returns:
        Mean distance in the points' units.
    """
    from scipy.spatial import cKDTree

    pts = _points(points, "points")
    A, B = check_transformation(T_est, "T_est"), check_transformation(T_gt, "T_gt")
    est = pts @ A[:3, :3].T + A[:3, 3]
    ref = pts @ B[:3, :3].T + B[:3, 3]
    return float(cKDTree(ref).query(est, k=1)[0].mean())
