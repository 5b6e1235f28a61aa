"""Registration and descriptor-matching metrics.

All functions take NumPy arrays (anything :func:`numpy.asarray` accepts), validate
shapes and raise :class:`ValueError` on malformed input. Angles are reported in
degrees; translations and distances are in the units of the input points
(metres for 3DMatch, unit-sphere units for the object protocol).

Conventions (see ``ECOSYSTEM.md`` section 4):

* **RRE / RTE** (GeoTransformer, DGR): the geodesic rotation angle
  ``arccos((trace(R_est^T R_gt) - 1) / 2)`` in degrees and the Euclidean
  translation distance ``||t_est - t_gt||``.
* **DCP Euler metrics** (``WangYueFt/dcp`` ``main.py`` ``test()``): MSE, RMSE and
  MAE between ``Rotation.from_matrix(R).as_euler('zyx', degrees=True)`` of the
  estimate and the ground-truth angles, *not* wrapped, averaged over the three
  components and all samples; the same statistics for translation vectors.
* **Inlier ratio / feature-match recall** (FCGF, Predator): a correspondence is
  an inlier when ``||T_gt(src) - tgt|| < tau1`` (0.1 m); a pair passes when its
  inlier ratio is ``>= tau2`` (0.05); FMR is the fraction of passing pairs.
* **Registration success** (DGR / GeoTransformer alternative to the
  ``gt.info`` RMSE test): ``RRE < 15 deg`` and ``RTE < 0.3 m``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = [
    "rotation_error_deg",
    "translation_error",
    "relative_pose_errors",
    "euler_errors",
    "translation_errors",
    "summarize_object_registration",
    "inlier_ratio",
    "feature_match_recall",
    "registration_success",
]

FloatOrArray = float | np.ndarray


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


def _homogeneous(x, name: str) -> np.ndarray:
    arr = _as_float_array(x, name)
    if arr.shape != (4, 4):
        raise ValueError(f"{name} must have shape (4, 4); got {arr.shape}")
    return arr


def _batched_homogeneous(x, name: str) -> np.ndarray:
    arr = _as_float_array(x, name)
    if arr.ndim != 3 or arr.shape[1:] != (4, 4) or arr.shape[0] == 0:
        raise ValueError(f"{name} must have shape (B, 4, 4) with B >= 1; got {arr.shape}")
    return arr


def _points(x, name: str) -> np.ndarray:
    arr = _as_float_array(x, name)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3); got {arr.shape}")
    return arr


def _error_stats(diff: np.ndarray) -> dict[str, float]:
    mse = float(np.mean(diff**2))
    return {"mse": mse, "rmse": float(np.sqrt(mse)), "mae": float(np.mean(np.abs(diff)))}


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
    Te = _as_float_array(T_est, "T_est")
    Tg = _as_float_array(T_gt, "T_gt")
    for arr, name in ((Te, "T_est"), (Tg, "T_gt")):
        if arr.ndim not in (2, 3) or arr.shape[-2:] != (4, 4):
            raise ValueError(f"{name} must have shape (4, 4) or (B, 4, 4); got {arr.shape}")
    _check_same_shape(Te, Tg, "T_est", "T_gt")
    return rotation_error_deg(Te, Tg), translation_error(Te, Tg)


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
    Te = _batched_homogeneous(T_est, "T_est")
    Tg = _batched_homogeneous(T_gt, "T_gt")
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
    T = _homogeneous(T_gt, "T_gt")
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


def registration_success(T_est, T_gt, rre_deg: float = 15.0, rte: float = 0.3) -> bool | np.ndarray:
    """Registration success test ``RRE < rre_deg and RTE < rte`` (DGR / GeoTransformer).

    This is the pose-error variant of registration recall, not the 3DMatch
    ``gt.info`` RMSE <= 0.2 m test; state which one a table uses.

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
    A, B = _homogeneous(T_est, "T_est"), _homogeneous(T_gt, "T_gt")
    est = pts @ A[:3, :3].T + A[:3, 3]
    ref = pts @ B[:3, :3].T + B[:3, 3]
    return float(cKDTree(ref).query(est, k=1)[0].mean())
