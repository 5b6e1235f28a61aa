"""The dragon benchmark: consecutive real laser range scans of the Stanford dragon.

Data: ``scans/dragon_range`` (15 scans 24 degrees apart on a turntable, ``poses.txt`` maps each
into a common frame). Each scan is voxelised at ``VOXEL`` = 2 mm (about 1 % of the 0.2 m object,
the 3DMatch ratio of 2.5 cm to a 3 m room); pair k registers scan k + 1 (source, turned by an
extra random rotation about its centroid drawn from ``default_rng((ROTATION_SEED, k))``) onto
scan k (target), the last pair closing the turn (336 -> 0 degrees). Keypoints are drawn with
``default_rng((KEYPOINT_SEED, crc32(cloud name)))``; matching and
RANSAC follow the 3DMatch protocol with every distance scaled by the voxel: tau1 = 4 voxels,
RANSAC distance 2 voxels, success when RRE < 15 deg and RTE < 12 voxels; Graphite patches of the
model's own radius in voxels (``register``'s default), FPFH radius swept over 2.5-12.5 voxels (max_nn 500).
"""

from __future__ import annotations

import os
import time
import zlib
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from graphite_features.errors import InvalidArgumentError
from graphite_features.extractor import GraphiteExtractor
from graphite_features.io.conversion import read_point_cloud, to_legacy_point_cloud
from graphite_features.metrics import SUCCESS_RRE_DEG

from .descriptors import DescriptorCache, FpfhMethod, GraphiteMethod
from .pair_protocol import RansacSettings, Thresholds
from .realscan import Pair, draw_keypoints, machine_line, run_benchmark, summary_table, sweep_table, write_outputs

FOLDER = Path("scans") / "dragon_range"
VOXEL = 0.002
#: Up to this many keypoints per scan: the 2 mm scans hold 2.8k-7.6k points, so 5000 would take nearly every
#: point of the smaller ones.
NUM_KEYPOINTS = 2000
KEYPOINT_SEED = 0
ROTATION_SEED = 0
FPFH_RADII_VOXELS = (2.5, 5.0, 7.5, 10.0, 12.5)
FPFH_MAX_NN = 500
#: Pairs of ``--quick``.
QUICK_PAIRS = 2
THRESHOLDS = Thresholds(tau1=4 * VOXEL, tau2=0.05, ransac_distance=2 * VOXEL, rre_deg=SUCCESS_RRE_DEG, rte=12 * VOXEL)


def read_poses(path: str | Path) -> dict[str, np.ndarray]:
    """``poses.txt``: lines ``name`` and 16 numbers (row-major 4x4 mapping the scan into the common frame)."""
    poses = {}
    for line in Path(path).read_text().splitlines():
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            continue
        if len(parts) != 17:
            raise InvalidArgumentError(f"{path}: expected a name and 16 numbers, got {len(parts)} fields")
        poses[parts[0]] = np.array([float(v) for v in parts[1:]]).reshape(4, 4)
    return poses


def _rotation_about_centroid(points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(4, 4) random rotation about the centroid of ``points``."""
    A = np.eye(4)
    A[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    c = points.mean(axis=0)
    A[:3, 3] = c - A[:3, :3] @ c
    return A


def load_dragon_pairs(folder: Path, quick: bool = False) -> tuple[dict[str, np.ndarray], list[Pair]]:
    """Voxelised clouds (scans, and rotated sources "NAME@rot") and the consecutive pairs."""
    poses = read_poses(folder / "poses.txt")
    names = sorted(poses, key=lambda n: int(n.rsplit("_", 1)[1]))
    scans = {n: np.asarray(to_legacy_point_cloud(read_point_cloud(folder / f"{n}.ply").points).voxel_down_sample(VOXEL).points)
             for n in names}
    clouds, pairs = {}, []
    for k in range(QUICK_PAIRS if quick else len(names)):
        tgt, src = names[k], names[(k + 1) % len(names)]
        A = _rotation_about_centroid(scans[src], np.random.default_rng((ROTATION_SEED, k)))
        rotated = scans[src] @ A[:3, :3].T + A[:3, 3]
        # source (rotated) -> source scan -> common frame -> target scan
        T = np.linalg.inv(poses[tgt]) @ poses[src] @ np.linalg.inv(A)
        clouds[f"{src}@rot{k}"] = rotated
        clouds[tgt] = scans[tgt]
        pairs.append(Pair(f"{tgt.rsplit('_', 1)[1]}<-{src.rsplit('_', 1)[1]}", f"{src}@rot{k}", tgt, T))
    return clouds, pairs


def evaluate(weights: str | os.PathLike | None = None, data: str | os.PathLike = "../shared/data", out: str | os.PathLike | None = None,
             methods: Sequence[str] = ("graphite", "fpfh"), quick: bool = False, *, cache: str | os.PathLike | None = "default",
             workers: int = 2, progress: bool = True, log: Callable[[str], None] = print,
             patch_radius_voxels: float | None = None, radius_scales: Sequence[float] = (1.0,)) -> dict:
    """Score Graphite (a weights file) and the FPFH sweep on the dragon pairs; arguments as
    :func:`graphite_bench.threedmatch.evaluate` (``quick``: the first 2 pairs), with Graphite's
    patch radius in voxels (None: the model's own, as ``register`` uses it) and its
    ``GraphiteExtractor.radius_scales``.

    Returns:
        dict with ``summary`` ({"dragon": {"graphite": {...}, "fpfh": {...}}}), ``sweep``, ``fpfh_best_radius``
        (metres), ``records``, ``seconds``, ``machine`` and ``settings``; writes ``dragon_pairs.csv``,
        ``dragon.json`` and ``dragon.md`` into ``out`` when given.
    """
    t0 = time.perf_counter()
    if set(methods) - {"graphite", "fpfh"} or not methods:
        raise InvalidArgumentError(f"methods must be a non-empty subset of ('graphite', 'fpfh'), got {list(methods)}")
    folder = Path(data) / FOLDER
    if not (folder / "poses.txt").is_file():
        raise InvalidArgumentError(f"{str(folder)!r} holds no poses.txt: pass the shared data folder as data")
    clouds, pairs = load_dragon_pairs(folder, quick)
    keypoints = {c: draw_keypoints(len(pts), NUM_KEYPOINTS, KEYPOINT_SEED, zlib.crc32(c.encode())) for c, pts in clouds.items()}
    chosen = []
    if "graphite" in methods:
        radius = None if patch_radius_voxels is None else patch_radius_voxels * VOXEL
        extractor = GraphiteExtractor(weights=weights, patch_radius=radius, voxel_size=VOXEL, radius_scales=radius_scales)
        chosen.append(GraphiteMethod(extractor))
    if "fpfh" in methods:
        chosen += [FpfhMethod(radius=f * VOXEL, normal_radius=2 * VOXEL, max_nn=FPFH_MAX_NN) for f in FPFH_RADII_VOXELS]
    cache_dir = (None if out is None else Path(out) / "cache") if cache == "default" else cache
    ransac = RansacSettings()
    log(f"dragon: {len(pairs)} pairs, voxel {VOXEL * 1000:g} mm, up to {NUM_KEYPOINTS} keypoints; {machine_line()}")
    result = run_benchmark(clouds, keypoints, {"dragon": pairs}, chosen, THRESHOLDS, ransac, cache=DescriptorCache(cache_dir),
                           workers=workers, show_progress=progress, log=log)
    settings = {"data": str(folder), "quick": quick, "pairs": len(pairs), "voxel": VOXEL, "num_keypoints": NUM_KEYPOINTS,
                "keypoint_seed": KEYPOINT_SEED, "rotation_seed": ROTATION_SEED, "weights": "bundled" if weights is None else str(weights),
                "patch_radius": extractor.patch_radius if "graphite" in methods else None,
                "radius_scales": list(extractor.options.radius_scales) if "graphite" in methods else None,
                "fpfh_radii_voxels": list(FPFH_RADII_VOXELS), "fpfh_max_nn": FPFH_MAX_NN,
                "thresholds": THRESHOLDS, "ransac": ransac}
    result.update(settings=settings, machine=machine_line(), wall_s=time.perf_counter() - t0)
    if out is not None:
        write_outputs(Path(out), "dragon", result, markdown(result), settings)
    return result


def markdown(result: dict) -> str:
    """The dragon summary and sweep tables with their settings."""
    s = result["settings"]
    th, rs = s["thresholds"], s["ransac"]
    v = s["voxel"]
    radius = "—" if s["patch_radius"] is None else f"{s['patch_radius'] / v:g}"
    text = (f"Stanford dragon range scans (`scans/dragon_range`), {s['pairs']} consecutive pairs 24 deg apart, the source turned by "
            f"a random rotation (seed {s['rotation_seed']}); voxel {v * 1000:g} mm, up to {s['num_keypoints']} random keypoints "
            f"per scan (seed {s['keypoint_seed']}); Graphite weights: {s['weights']}, patches of {radius} voxels; "
            f"FPFH radius in voxels swept (max_nn {s['fpfh_max_nn']}, normals within 2 voxels), chosen by FMR. Inlier: tau1 = "
            f"{th.tau1 / v:g} voxels; FMR: inlier ratio >= {th.tau2:g}; RR: RANSAC as for 3DMatch (distance {th.ransac_distance / v:g} "
            f"voxels, {rs.max_iteration} iterations, confidence {rs.confidence:g}), success when RRE < {th.rre_deg:g} deg and "
            f"RTE < {th.rte / v:g} voxels ({th.rte * 1000:g} mm). Wall time {result['wall_s']:.0f} s ({result['machine']}).\n\n")
    return text + summary_table(result) + "\n\nFPFH radius sweep in metres (no RANSAC):\n\n" + sweep_table(result) + "\n"
