"""The work :func:`~graphite_features.reconstruct` sends to its workers: read a scan, describe it, register a pair.

Each task takes file paths and small settings and returns small results, so it runs the same on
this machine's process pool and on a Dask cluster (whose workers must see the same files). A
described scan is one ``.npz`` (:func:`scan_arrays`): the prepared cloud (points and unit normals,
float32), the patch descriptors and the indices of the points they stand for, the sensor position
and the cloud's centroid and covariance. Pairs read two of them; nothing else is kept in memory.
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import open3d as o3d

from ..batch import _one_line
from ..config import RegistrationConfig
from ..consensus import FreeSpace
from ..errors import GraphiteWarning
from ..extractor import GraphiteExtractor
from ..io.conversion import PointSet, read_point_cloud, to_legacy_point_cloud
from ..patches import point_spacing
from ..pipeline import (
    RegistrationFailed,
    describe_cloud,
    filter_consistent,
    match_correspondences,
    match_support,
    pick_seeds,
    prepare_cloud,
    refine_icp,
    solve_ransac,
)
from ..registration import estimate_voxel_size, register_described
from .verify import Shape, rms_motion

reg = o3d.pipelines.registration

#: Suffix of the files :func:`save_input_cloud` writes for clouds given in memory.
INPUT_SUFFIX = ".cloud.npz"
#: Bumped when a pair's record changes: records of another version are registered again.
RECORD_VERSION = 4
#: Described scans a worker keeps loaded (pairs are sent in an order that reuses them).
LOADED_SCANS = 8


@dataclass(frozen=True)
class DescribeSettings:
    """How every scan is prepared and described: ``register``'s stages at ``voxel``.

    Attributes:
        voxel: the voxel in the scans' units.
        describer: ``"fpfh"`` or a :class:`~graphite_features.GraphiteExtractor` (one thread).
        config: ``register``'s factors (normals, FPFH radius, seed counts).
        seed: seeds the choice of patches.
    """

    voxel: float
    describer: GraphiteExtractor | str
    config: RegistrationConfig
    seed: int = 0


#: ``PairSettings.mode`` values.
PAIR_MODES = ("screen", "full")


@dataclass(frozen=True)
class PairSettings:
    """How a pair is registered and measured.

    Attributes:
        voxel, config, seed: ``register_described``'s.
        mode: ``"full"``: ``register_described`` as ``register`` runs it (the consensus stage where
            RANSAC's support is weak, then ICP). ``"screen"``: RANSAC alone first; a pose with fewer
            than ``min_support`` inliers is measured as it is (no ICP, no consensus stage: most
            candidate pairs of a large job do not overlap, and this rejects them at a fifth of the
            cost); one with at least ``config.weak_support`` gets ICP, which is ``"full"``'s result
            exactly; one in between gets ICP from RANSAC's pose.
        min_support: the support below which ``"screen"`` stops.
        support_voxels: inlier distance of the support count, in voxels.
        information_voxels: correspondence distance of the information matrix, in voxels.
    """

    voxel: float
    config: RegistrationConfig
    seed: int = 0
    mode: str = "full"
    min_support: int = 8
    support_voxels: float = 4.0
    information_voxels: float = 1.5


@dataclass
class DescribedScan:
    """A described scan read back from its ``.npz``.

    Attributes:
        cloud: the prepared PointSet (M points, float64, unit normals, the sensor as ``viewpoint``).
        descriptors: (S, D) float32; indices: (S,) int64 rows of ``cloud.points`` they stand for.
        sensor: (3,) sensor position in the scan's frame, or None.
        centroid: (3,) and covariance: (3, 3) of the prepared points.
    """

    cloud: PointSet
    descriptors: np.ndarray
    indices: np.ndarray
    sensor: np.ndarray | None
    centroid: np.ndarray
    covariance: np.ndarray


def save_input_cloud(cloud: PointSet, path: Path) -> None:
    """Write a cloud given in memory (points, normals if any, viewpoint if any) for the workers to read."""
    arrays = {"points": cloud.points}
    if cloud.normals is not None:
        arrays["normals"] = cloud.normals
    if cloud.viewpoint is not None:
        arrays["viewpoint"] = np.asarray(cloud.viewpoint, dtype=np.float64)
    write_npz(path, arrays)


def write_npz(path: Path, arrays: dict) -> None:
    """``np.savez`` to a temporary name beside ``path``, then renamed: an interrupted write leaves no half file."""
    path = Path(path)
    tmp = path.with_name(path.name + ".part")
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
    tmp.replace(path)


def read_scan(path: str) -> PointSet:
    """A scan file as a PointSet: any format :func:`~graphite_features.read_point_cloud` reads, or a saved in-memory cloud."""
    if str(path).endswith(INPUT_SUFFIX):
        with np.load(path) as z:
            return PointSet(z["points"].astype(np.float64), z["normals"].astype(np.float64) if "normals" in z else None,
                            z["viewpoint"] if "viewpoint" in z else None)
    return read_point_cloud(path)


def inspect_scan(path: str) -> dict:
    """What the scale checks need of one scan: ``points``, ``spacing`` and ``voxel_estimate`` (its units)."""
    ps = read_scan(path)
    return {"points": len(ps.points), "spacing": float(point_spacing(ps.points)), "voxel_estimate": float(estimate_voxel_size(ps))}


def describe_scan(settings: DescribeSettings, path: str, viewpoint) -> dict[str, np.ndarray]:
    """Prepare and describe one scan as ``register`` does; returns the arrays of its ``.npz``.

    ``viewpoint``: the sensor (3,) in the scan's frame, or None for the one the file carries (if any).
    """
    ps = read_scan(path)
    sensor = None if viewpoint is None and ps.viewpoint is None else np.asarray(
        viewpoint if viewpoint is not None else ps.viewpoint, dtype=np.float64)
    prepared = prepare_cloud(ps, settings.voxel, config=settings.config, name=Path(path).name)
    seeds = pick_seeds(prepared, settings.describer, config=settings.config, seed=settings.seed)
    desc, idx = describe_cloud(prepared, seeds, features=settings.describer, voxel_size=settings.voxel, config=settings.config,
                               viewpoint=sensor)
    pts = prepared.points
    return {"points": pts.astype(np.float32), "normals": prepared.normals.astype(np.float32),
            "descriptors": np.asarray(desc, dtype=np.float32), "indices": np.asarray(idx, dtype=np.int64),
            "sensor": np.zeros(0) if sensor is None else sensor, "centroid": pts.mean(axis=0), "covariance": np.cov(pts.T, bias=True)}


def load_described(path: str | Path) -> DescribedScan:
    """Read a described scan's ``.npz`` (see :func:`describe_scan`)."""
    with np.load(path) as z:
        sensor = z["sensor"] if z["sensor"].size == 3 else None
        cloud = PointSet(z["points"].astype(np.float64), z["normals"].astype(np.float64), sensor)
        return DescribedScan(cloud, z["descriptors"], z["indices"], sensor, z["centroid"], z["covariance"])


_loaded: OrderedDict[str, DescribedScan] = OrderedDict()


def _cached(path: str) -> DescribedScan:
    """:func:`load_described` with the last :data:`LOADED_SCANS` kept (a worker's pairs share scans)."""
    key = str(path)
    if key in _loaded:
        _loaded.move_to_end(key)
        return _loaded[key]
    scan = load_described(key)
    _loaded[key] = scan
    while len(_loaded) > LOADED_SCANS:
        _loaded.popitem(last=False)
    return scan


def register_pair(settings: PairSettings, source_file: str, target_file: str) -> dict:
    """Register two described scans with ``register_described`` (see :class:`PairSettings` ``mode``) and measure the result.

    Returns a JSON-ready record: the pose's :func:`measure_pose` fields (``transformation`` maps the
    source into the target), ``matches`` (mutual descriptor matches), ``runner_up`` (the support of
    the best other pose, :func:`runner_up`), ``mode``, ``full`` (True when the pose is what
    ``register`` would return). A pair screened out holds only
    ``transformation``, ``matches``, ``support``, ``mode`` and ``full``.
    """
    a, b = _cached(source_file), _cached(target_file)
    v, cfg = settings.voxel, settings.config
    distance = settings.support_voxels * v
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GraphiteWarning)  # a failed pair is an outcome here, judged below
        try:
            matches = match_correspondences(a.descriptors, a.indices, b.descriptors, b.indices)
        except RegistrationFailed:
            matches = np.zeros((0, 2), dtype=np.int32)
        common = dict(seed=settings.seed, viewpoint=(a.sensor, b.sensor), num_threads=1)
        full = settings.mode == "full"
        if full:
            T = np.asarray(register_described(a.cloud, b.cloud, (a.descriptors, a.indices), (b.descriptors, b.indices), v,
                                              config=cfg, **common).transformation)
        else:
            T = np.asarray(register_described(a.cloud, b.cloud, (a.descriptors, a.indices), (b.descriptors, b.indices), v, icp=False,
                                              config=dataclasses.replace(cfg, estimator="ransac"), **common).transformation)
            support = match_support(a.cloud, b.cloud, matches, T, distance) if len(matches) else 0
            if support < settings.min_support:  # screened out: the pair is not verified, so its other measures are not needed
                return {"transformation": T.tolist(), "matches": int(len(matches)), "support": int(support), "mode": settings.mode,
                        "full": False}
            T = np.asarray(_icp(a, b, T, settings).transformation)
            full = support >= cfg.weak_support  # what register_described returns then: RANSAC's pose refined by ICP
    record = {**measure_pose(a, b, T.copy(), matches, settings), "matches": int(len(matches)), "mode": settings.mode, "full": bool(full)}
    record["runner_up"] = runner_up(a, b, matches, np.asarray(record["transformation"]), settings)[1]
    return record


def _icp(a: DescribedScan, b: DescribedScan, T: np.ndarray, settings: PairSettings) -> reg.RegistrationResult:
    """``register``'s point-to-plane ICP of scan a onto scan b from T (4, 4)."""
    return refine_icp(a.cloud, b.cloud, np.asarray(T, dtype=np.float64), settings.config.icp_distance_factor * settings.voxel,
                      seed=settings.seed)


def _legacy(scan: DescribedScan) -> o3d.geometry.PointCloud:
    return to_legacy_point_cloud(scan.cloud.points, scan.cloud.normals)


def _information(src: o3d.geometry.PointCloud, tgt: o3d.geometry.PointCloud, T: np.ndarray, settings: PairSettings) -> np.ndarray:
    """Open3D's (6, 6) information matrix of the pose T (source into target) at ``information_voxels``."""
    return np.asarray(reg.get_information_matrix_from_point_clouds(src, tgt, settings.information_voxels * settings.voxel, T))


def measure_pose(a: DescribedScan, b: DescribedScan, T: np.ndarray, matches: np.ndarray, settings: PairSettings) -> dict:
    """What the verification reads of a pose T (4, 4) mapping scan a into scan b.

    Keys: ``transformation`` (4x4 list), ``support`` (mutual matches within ``support_voxels``),
    ``fitness`` and ``fitness_target`` (share of a's points within ICP's distance of b, and of b's of
    a), ``free_space`` (:class:`~graphite_features.consensus.FreeSpace`'s violation; None without both
    sensors) and ``information`` (6x6, Open3D's from the two clouds at ``information_voxels``).
    """
    v = settings.voxel
    distance = settings.support_voxels * v
    src, tgt = _legacy(a), _legacy(b)
    icp_distance = settings.config.icp_distance_factor * v
    there = reg.evaluate_registration(src, tgt, icp_distance, T)
    back = reg.evaluate_registration(tgt, src, icp_distance, np.linalg.inv(T))
    free = None
    if a.sensor is not None and b.sensor is not None:
        free = FreeSpace(a.cloud.points, a.sensor, b.cloud.points, b.sensor, cell=distance / 2, margin=distance).violation(T)
    info = _information(src, tgt, T, settings)
    return {"transformation": T.tolist(), "support": int(match_support(a.cloud, b.cloud, matches, T, distance)) if len(matches) else 0,
            "fitness": float(there.fitness), "fitness_target": float(back.fitness), "free_space": None if free is None else float(free),
            "information": info.tolist()}


def runner_up(a: DescribedScan, b: DescribedScan, matches: np.ndarray, T: np.ndarray, settings: PairSettings) -> tuple[np.ndarray, int]:
    """The best other pose and its support: RANSAC (as ``register`` runs it) on the matches ``T`` leaves out.

    A scene with a symmetric layout or repeated structure offers two poses that each explain a
    share of the matches; a pose is trustworthy when it explains clearly more than any other. A pose
    within ``support_voxels`` RMS of ``T`` (over the source) is the same pose and counts 0.

    Returns:
        ((4, 4) the other pose (``T`` when there is none), its support among the matches left out).
    """
    v, cfg = settings.voxel, settings.config
    distance = settings.support_voxels * v
    if len(matches) < 3:
        return T, 0
    moved = a.cloud.points[matches[:, 0]] @ T[:3, :3].T + T[:3, 3]
    rest = matches[np.linalg.norm(moved - b.cloud.points[matches[:, 1]], axis=1) >= distance]
    if len(rest) < 3:
        return T, 0
    corres = filter_consistent(a.cloud, b.cloud, rest, cfg.consistency_distance_factor * v, seed=settings.seed)
    other = np.asarray(solve_ransac(a.cloud, b.cloud, corres, cfg.ransac_distance_factor * v, config=cfg, seed=settings.seed).transformation)
    if rms_motion(np.linalg.inv(T) @ other, Shape(a.centroid, a.covariance)) < distance:
        return T, 0
    return other, match_support(a.cloud, b.cloud, rest, other, distance)


def refine_pair(settings: PairSettings, source_file: str, target_file: str, start: np.ndarray) -> dict:
    """Point-to-plane ICP of two described scans from ``start`` (4, 4), as ``register`` refines.

    Returns ``transformation`` (4x4), ``fitness`` and ``information`` (6x6) as :func:`register_pair`'s.
    """
    a, b = _cached(source_file), _cached(target_file)
    result = _icp(a, b, start, settings)
    T = np.asarray(result.transformation).copy()
    return {"transformation": T.tolist(), "fitness": float(result.fitness), "information": _information(_legacy(a), _legacy(b), T, settings).tolist()}


def run_task(fn, *args) -> tuple[object, str | None, float, list[str]]:
    """``fn(*args)`` as a batch task: (value or None, error or None, seconds, GraphiteWarning messages).

    One failing scan or pair must not stop the run: its error comes back as one line.
    """
    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", GraphiteWarning)
        try:
            value, error = fn(*args), None
        except Exception as exc:
            value, error = None, _one_line(exc)
    notes = list(dict.fromkeys(str(w.message) for w in caught if issubclass(w.category, GraphiteWarning)))
    return value, error, time.perf_counter() - t0, notes


def worker_task(fn, *args):
    """:func:`run_task` in a worker process: torch and Open3D on one thread there (parallelism comes from the workers)."""
    import torch

    torch.set_num_threads(1)
    o3d.utility.set_max_threads(1)
    return run_task(fn, *args)
