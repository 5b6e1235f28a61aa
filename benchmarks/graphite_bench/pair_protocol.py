"""The pair protocol shared by the real-scan benchmarks (3DMatch and the dragon scans).

For a source/target pair with keypoints and their descriptors: nearest-neighbour matching in
descriptor space (plain and mutual), inlier ratios under the ground truth, and Open3D
correspondence RANSAC on the same keypoints and plain matches; then per-benchmark summaries
(feature-match recall, mean inlier ratio, registration recall).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from graphite_features.config import RegistrationConfig
from graphite_features.matching import match_plain_and_mutual
from graphite_features.metrics import SUCCESS_RRE_DEG, SUCCESS_RTE, registration_success, relative_pose_errors
from graphite_features.pipeline import MIN_CORRESPONDENCES, solve_ransac

from .metrics import feature_match_recall, inlier_ratio


@dataclass(frozen=True)
class Thresholds:
    """Distances of the protocol, in the clouds' units.

    Attributes:
        tau1: a match is an inlier when the ground truth brings it within tau1 (3DMatch: 0.1 m).
        tau2: a pair passes feature matching when its inlier ratio is >= tau2 (0.05).
        ransac_distance: RANSAC inlier distance and distance-checker threshold (Predator: 0.05 m).
        rre_deg, rte: registration success when RRE < rre_deg and RTE < rte (15 deg, 0.3 m).
    """

    tau1: float = 0.1
    tau2: float = 0.05
    ransac_distance: float = 0.05
    rre_deg: float = SUCCESS_RRE_DEG
    rte: float = SUCCESS_RTE


@dataclass(frozen=True)
class RansacSettings:
    """Open3D ``registration_ransac_based_on_correspondence`` settings (3DMatch/Predator style).

    Point-to-point estimation without scaling, ``ransac_n`` = 3, edge-length (0.9) and distance
    checkers, at most ``max_iteration`` iterations with ``confidence``; seeded and single-threaded
    through ``graphite_features.pipeline.reproducible_open3d`` so every run gives the same poses.
    With ``mutual``, RANSAC also runs on the mutual matches (``register``'s default matching; the
    plain ones where fewer than 3 are mutual, as ``register`` falls back), giving ``rr_mutual``
    beside ``rr``.
    """

    max_iteration: int = 50_000
    confidence: float = 0.999
    edge_length: float = 0.9
    seed: int = 0
    mutual: bool = False

    @property
    def ransac_n(self) -> int:
        """Correspondences per RANSAC sample: 3, as ``register``'s solver draws them."""
        return MIN_CORRESPONDENCES

    def config(self) -> RegistrationConfig:
        """These settings as the SDK's solver (:func:`graphite_features.pipeline.solve_ransac`) takes them:
        every hypothesis scored on every keypoint, whatever ``register``'s default, so the harness's
        registration recall stays comparable between releases."""
        return RegistrationConfig(max_iteration=self.max_iteration, confidence=self.confidence,
                                  edge_length_similarity=self.edge_length, ransac_evaluation_points="all")


def nearest_matches(src_desc: np.ndarray, tgt_desc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest neighbours in descriptor space with :func:`graphite_features.match`, plain and mutual.

    Args:
        src_desc: (S, D) source descriptors; tgt_desc: (T, D) target descriptors.

    Returns:
        ``(plain, mutual)``: (S, 2) int32 rows (source index, nearest target index) and the
        (K, 2) int32 subset whose target's nearest source is that source, sorted by source index.
    """
    return match_plain_and_mutual(src_desc, tgt_desc)


def match_pair(src_kp: np.ndarray, tgt_kp: np.ndarray, src_desc: np.ndarray, tgt_desc: np.ndarray,
               T_gt: np.ndarray, tau1: float) -> dict:
    """Match source to target descriptors and measure the matches against the ground truth.

    Args:
        src_kp, tgt_kp: (S, 3) and (T, 3) keypoint coordinates.
        src_desc, tgt_desc: (S, D) and (T, D) descriptors, row-aligned with the keypoints.
        T_gt: (4, 4) maps source into the target frame.
        tau1: inlier distance.

    Returns:
        ``inlier_ratio`` and ``inlier_ratio_mutual`` (floats), ``matches`` and ``matches_mutual``
        (counts), ``corres`` ((S, 2) int32 plain matches, for RANSAC) and ``corres_mutual``
        ((K, 2) int32, the mutual subset).
    """
    plain, mutual = nearest_matches(src_desc, tgt_desc)
    ir = lambda m: inlier_ratio(src_kp[m[:, 0]], tgt_kp[m[:, 1]], T_gt, tau1) if len(m) else 0.0  # noqa: E731
    return {"inlier_ratio": ir(plain), "inlier_ratio_mutual": ir(mutual), "matches": len(plain),
            "matches_mutual": len(mutual), "corres": plain, "corres_mutual": mutual}


def ransac_pose(src_kp: np.ndarray, tgt_kp: np.ndarray, corres: np.ndarray, distance: float,
                settings: RansacSettings) -> np.ndarray:
    """(4, 4) pose mapping source into target from the SDK's correspondence RANSAC
    (:func:`graphite_features.pipeline.solve_ransac`, the solver ``register`` runs).

    ``corres`` is (K, 2) int (source row, target row) into ``src_kp`` / ``tgt_kp``.
    """
    result = solve_ransac(src_kp, tgt_kp, corres, distance, config=settings.config(), seed=settings.seed)
    return np.asarray(result.transformation).copy()


def pose_errors(T_est: np.ndarray, T_gt: np.ndarray, th: Thresholds) -> dict:
    """``rre`` (degrees), ``rte`` (units) and ``success`` of an estimated pose."""
    rre, rte = relative_pose_errors(T_est, T_gt)
    return {"rre": float(rre), "rte": float(rte), "success": bool(registration_success(T_est, T_gt, th.rre_deg, th.rte))}


def registration_fields(src_kp: np.ndarray, tgt_kp: np.ndarray, matches: dict, T_gt: np.ndarray, th: Thresholds,
                        settings: RansacSettings) -> dict:
    """RANSAC on one pair's matches (from :func:`match_pair`) and the pose errors: ``rre``, ``rte``,
    ``success`` on the plain matches, and with ``settings.mutual`` ``rre_mutual``, ``rte_mutual``,
    ``success_mutual`` on the mutual ones (the plain ones where fewer than 3 are mutual)."""
    out = pose_errors(ransac_pose(src_kp, tgt_kp, matches["corres"], th.ransac_distance, settings), T_gt, th)
    if settings.mutual:
        corres = matches["corres_mutual"] if len(matches["corres_mutual"]) >= settings.ransac_n else matches["corres"]
        errors = pose_errors(ransac_pose(src_kp, tgt_kp, corres, th.ransac_distance, settings), T_gt, th)
        out.update({f"{k}_mutual": v for k, v in errors.items()})
    return out


def summarize(records: Sequence[dict], th: Thresholds) -> dict:
    """Benchmark figures from per-pair records of one method (see :func:`match_pair`, :func:`pose_errors`).

    Returns:
        ``pairs``, ``fmr`` / ``fmr_mutual`` (share of pairs with inlier ratio >= tau2),
        ``inlier_ratio`` / ``inlier_ratio_mutual`` (means over pairs), ``matches_mutual`` (mean),
        and when poses were estimated for some pairs ``rr`` (registration recall over those
        ``rr_pairs`` pairs) with ``median_rre`` / ``median_rte`` over the successful pairs (None
        if there are none), and ``rr_mutual`` where they were also estimated from mutual matches.
    """
    ir = np.array([r["inlier_ratio"] for r in records])
    irm = np.array([r["inlier_ratio_mutual"] for r in records])
    out = {"pairs": len(records), "fmr": feature_match_recall(ir, th.tau2), "fmr_mutual": feature_match_recall(irm, th.tau2),
           "inlier_ratio": float(ir.mean()), "inlier_ratio_mutual": float(irm.mean()),
           "matches_mutual": float(np.mean([r["matches_mutual"] for r in records]))}
    registered = [r for r in records if r.get("success") is not None]
    if registered:
        ok = [r for r in registered if r["success"]]
        out["rr"] = len(ok) / len(registered)
        out["rr_pairs"] = len(registered)
        out["median_rre"] = float(np.median([r["rre"] for r in ok])) if ok else None
        out["median_rte"] = float(np.median([r["rte"] for r in ok])) if ok else None
    mutual = [r for r in registered if r.get("success_mutual") is not None]
    if mutual:
        out["rr_mutual"] = sum(r["success_mutual"] for r in mutual) / len(mutual)
    return out
