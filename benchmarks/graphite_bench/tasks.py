"""Benchmarks that run Graphite and Open3D FPFH side by side, same solver, same seeds and poses.

Each function returns plain dicts (one row per method) so scripts can print or save them.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import open3d as o3d

from graphite_features.config import RegistrationConfig
from graphite_features.extractor import GraphiteExtractor
from graphite_features.matching import match_plain_and_mutual
from graphite_features.metrics import registration_success, relative_pose_errors, rotation_error_deg
from graphite_features.patches import select_seeds
from graphite_features.pipeline import describe_cloud, prepare_cloud
from graphite_features.registration import estimate_voxel_size, register

from .metrics import feature_match_recall, inlier_ratio, summarize_object_registration, symmetric_alignment_error
from .protocols import iter_object_pairs

reg = o3d.pipelines.registration


#: ADD-S success threshold for unit-sphere objects (5 % of the object radius).
ADDS_SUCCESS = 0.05


def _scaled(features: str, extractor: GraphiteExtractor | None, source, config: RegistrationConfig | None,
            voxel: float | None = None):
    """``register``'s ``features=``: ``extractor`` with register's default patch radius (the
    model's radius in voxels, or ``patch_radius_factor`` voxels), so that a benchmark's patches
    follow each cloud's voxel size as the default extractor's do; ``features`` itself for FPFH or
    without an extractor."""
    if extractor is None or features == "fpfh":
        return features
    cfg = config or RegistrationConfig()
    voxel = estimate_voxel_size(np.asarray(source, dtype=np.float64)) if voxel is None else voxel
    return at_voxel(extractor, voxel, cfg.patch_radius_factor)


def at_voxel(extractor: GraphiteExtractor, voxel: float, factor: float | None = None) -> GraphiteExtractor:
    """``extractor`` describing at ``voxel``: the model's radius in voxels, or ``factor`` voxels when given."""
    return extractor.replace(voxel_size=voxel, patch_radius=None if factor is None else factor * voxel)


def object_registration(mesh_paths, *, features: str, pairs_per_mesh: int = 5, seed: int = 0, noise_sigma: float = 0.0,
                        resample_target: bool = True, crop_ratio: float | None = None, icp: bool = True,
                        extractor: GraphiteExtractor | None = None, config: RegistrationConfig | None = None,
                        num_points: int = 1024) -> dict:
    """DCP-style object registration on unit-normalised meshes.

    Returns:
        dict with the DCP metrics of :func:`summarize_object_registration` (degrees / units),
        ``adds_success_rate`` (symmetric alignment error < 0.05, which also accepts a symmetric
        shape laid onto itself), ``seconds_per_pair``, ``num_pairs`` and ``per_mesh``
        (mesh name -> list of (rotation error deg, ADD-S)).
    """
    T_est, T_gt, euler, seconds, adds = [], [], [], [], []
    per_mesh: dict[str, list] = {}
    for name, pair in iter_object_pairs(mesh_paths, seed, pairs_per_mesh, num_points=num_points, noise_sigma=noise_sigma,
                                        resample_target=resample_target, crop_ratio=crop_ratio):
        t0 = time.perf_counter()
        result = register(pair.source, pair.target, features=_scaled(features, extractor, pair.source, config),
                          icp=icp, seed=seed, config=config)
        seconds.append(time.perf_counter() - t0)
        T = np.asarray(result.transformation)
        T_est.append(T)
        T_gt.append(pair.T_gt)
        euler.append(pair.euler_deg)
        adds.append(symmetric_alignment_error(pair.source, T, pair.T_gt))
        per_mesh.setdefault(name, []).append((float(rotation_error_deg(T, pair.T_gt)), adds[-1]))
    summary = summarize_object_registration(np.stack(T_est), np.stack(T_gt), euler_gt_deg=np.stack(euler))
    summary["adds_success_rate"] = float(np.mean(np.asarray(adds) < ADDS_SUCCESS))
    summary["seconds_per_pair"] = float(np.mean(seconds))
    summary["per_mesh"] = per_mesh
    return summary


def best_fpfh_radius(mesh_paths, factors=(2.5, 5.0, 7.5, 10.0), **kwargs) -> tuple[float, dict[float, dict]]:
    """Sweep FPFH's radius (in voxels) on the given pairs; returns the best factor (by success
    rate, then rotation MAE) and every sweep result."""
    results = {}
    for f in factors:
        cfg = dataclasses.replace(RegistrationConfig(), fpfh_radius_factor=f)
        results[f] = object_registration(mesh_paths, features="fpfh", config=cfg, **kwargs)
    best = max(results, key=lambda f: (results[f]["success_rate"], -results[f]["rot_mae"]))
    return best, results


def scan_descriptor_matching(src: np.ndarray, ref: np.ndarray, T_gt: np.ndarray, *, features: str, voxel: float = 0.025,
                             num_seeds: int = 5000, seed: int = 0, tau1: float = 0.1, tau2: float = 0.05,
                             extractor: GraphiteExtractor | None = None,
                             fpfh_radius_factor: float = 5.0, patch_radius_factor: float | None = None,
                             anchor: str = "seeds") -> dict:
    """Inlier ratio of descriptor matches on a scan pair (3DMatch convention: tau1 0.1 m, tau2 0.05).

    Both clouds are voxelised at ``voxel``, ``num_seeds`` random seeds are described, descriptors
    are matched by nearest neighbour, plain and mutual (under ``"mutual"``), and a match is an
    inlier when the ground-truth-aligned points lie within ``tau1``. For Graphite, ``anchor`` picks
    the point a descriptor stands for: its seed (patch centre) or its detected keypoint.
    """
    cfg = dataclasses.replace(RegistrationConfig(), fpfh_radius_factor=fpfh_radius_factor)
    s, r = prepare_cloud(src, voxel, config=cfg, name="src"), prepare_cloud(ref, voxel, config=cfg, name="ref")
    seeds_s = select_seeds(s.points, num_seeds, default_count=num_seeds, method="random", rng_seed=seed)
    seeds_r = select_seeds(r.points, num_seeds, default_count=num_seeds, method="random", rng_seed=seed + 1)
    describer = "fpfh"
    if features == "graphite":
        describer = at_voxel(extractor or GraphiteExtractor(), voxel, patch_radius_factor or cfg.patch_radius_factor)
    t0 = time.perf_counter()
    fs, idx_s = describe_cloud(s, seeds_s, features=describer, voxel_size=voxel, config=cfg, anchor=anchor)
    fr, idx_r = describe_cloud(r, seeds_r, features=describer, voxel_size=voxel, config=cfg, anchor=anchor)
    kp_s, kp_r = s.points[idx_s], r.points[idx_r]
    seconds = time.perf_counter() - t0

    def scored(pairs: np.ndarray) -> dict:
        ir = inlier_ratio(kp_s[pairs[:, 0]], kp_r[pairs[:, 1]], T_gt, tau1=tau1)
        return {"inlier_ratio": float(ir), "feature_match_recall": float(feature_match_recall([ir], tau2=tau2)),
                "num_matches": int(len(pairs))}

    plain, mutual = match_plain_and_mutual(fs, fr)
    return {**scored(plain), "describe_seconds": seconds, "mutual": scored(mutual)}


def scan_registration(src, ref, T_gt, *, features: str, seeds=range(10), voxel: float = 0.025,
                      extractor: GraphiteExtractor | None = None, anchor: str = "seeds") -> dict:
    """Registration success over several seeds (3DMatch rule: RRE < 15 deg and RTE < 0.3 m)."""
    ok, rre, rte, secs = [], [], [], []
    for sd in seeds:
        t0 = time.perf_counter()
        result = register(src, ref, voxel, features=_scaled(features, extractor, src, None, voxel), seed=int(sd),
                          anchor=anchor)
        secs.append(time.perf_counter() - t0)
        e_r, e_t = relative_pose_errors(np.asarray(result.transformation), T_gt)
        rre.append(e_r)
        rte.append(e_t)
        ok.append(bool(registration_success(np.asarray(result.transformation), T_gt)))
    return {"success_rate": float(np.mean(ok)), "median_rre": float(np.median(rre)), "median_rte": float(np.median(rte)),
            "seconds_per_run": float(np.mean(secs))}
