"""The stages of :func:`~graphite_features.register`, one public function each.

``register`` is these calls in order (after the cascade's first pass, :mod:`graphite_features.cascade`,
when that does not settle the pair); code that needs one stage alone (scoring matches without RANSAC,
timing each stage, a custom solver) calls them directly and gets the same results::

    src_d = prepare_cloud(src, voxel)                      # voxel-downsample, unit normals
    seeds = pick_seeds(src_d, extractor)                   # the extractor's num_seeds, farthest points
    desc, where = describe_cloud(src_d, seeds, features=extractor, voxel_size=voxel)
    matches = match_correspondences(desc_s, where_s, desc_t, where_t)  # (K, 2) int32 point indices
    corres = filter_consistent(src_d, tgt_d, matches, 4 * voxel)       # the consistent ones (config switch)
    result = solve_ransac(src_d, tgt_d, corres, 1.5 * voxel)          # Open3D correspondence RANSAC
    pose = result.transformation
    if match_support(src_d, tgt_d, matches, pose, 4 * voxel) < 30:     # few inliers: the consensus stage
        candidates = candidate_correspondences(desc_s, where_s, desc_t, where_t)
        pose = solve_consensus(src_d, tgt_d, candidates, 4 * voxel, viewpoints=(sensor_s, sensor_t),
                               priors=pose[None]).transformation
    result = refine_icp(src_d, tgt_d, pose, voxel)                    # point-to-plane ICP

``RegistrationConfig(estimator="ransac")`` skips the consensus stage; ``dense_pass`` gives it the
descriptors of a second pick with twice the patches too (see
:func:`~graphite_features.registration.register_described`).
"""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Callable

import numpy as np
import open3d as o3d

from .config import EVERY_POINT, RegistrationConfig
from .consensus import ConsensusResult, FreeSpace, consensus_pose
from .consistency import consistent_correspondences
from .errors import GraphiteWarning, InvalidArgumentError, check_positive, check_transformation, check_viewpoint
from .extractor import MIN_CLOUD_POINTS, GraphiteExtractor
from .io.conversion import PointSet, as_point_set, estimate_normals, orient_normals, to_legacy_point_cloud
from .matching import match, match_candidates
from .patches import select_seeds

reg = o3d.pipelines.registration

#: Fewest correspondences RANSAC can solve from (it samples 3 at a time).
MIN_CORRESPONDENCES = 3
#: Point-to-plane ICP iterations of :func:`refine_icp`.
ICP_MAX_ITERATION = 50


class RegistrationFailed(InvalidArgumentError):
    """A stage found too little to go on (too few patches above ``min_score``, or too few matches).

    :func:`~graphite_features.register` turns it into its documented failure result (identity,
    fitness 0, a GraphiteWarning); a caller of the stages sees it as this exception.
    """


class TooFewPointsError(InvalidArgumentError):
    """:func:`prepare_cloud`'s voxel leaves fewer than 16 of a cloud's points; ``kept``, ``total``
    and ``name`` say which cloud and how many, ``advice`` what to do."""

    def __init__(self, voxel: float, kept: int, total: int, name: str, advice: str = "use a smaller voxel_size") -> None:
        self.voxel, self.kept, self.total, self.name = voxel, kept, total, name
        super().__init__(f"voxel_size={voxel:g} leaves only {kept} of the {name}'s {total} points ({MIN_CLOUD_POINTS} "
                         f"needed); {advice}")


@contextlib.contextmanager
def reproducible_open3d(seed: int):
    """Seed Open3D's RNG and run it on one thread, restoring the thread count afterwards.

    Open3D's RANSAC draws from one shared generator inside a parallel loop, so a seed alone does
    not make it repeatable (Open3D issues #7475, #6169); a single thread does.
    """
    previous = o3d.utility.get_max_threads()
    o3d.utility.random.seed(int(seed))
    o3d.utility.set_max_threads(1)
    try:
        yield
    finally:
        o3d.utility.set_max_threads(previous)


def prepare_cloud(cloud, voxel_size: float, *, config: RegistrationConfig | None = None, name: str = "cloud") -> PointSet:
    """Voxel-downsample a cloud and give it unit normals: the first stage of ``register``.

    Normals the cloud carries are averaged per voxel and kept; a cloud without them (or with a
    voxel whose normals cancel out) gets normals estimated within ``config.normal_radius_factor``
    voxels (``normal_max_nn`` neighbours).

    Args:
        cloud: any supported cloud (not modified), at least 16 points.
        voxel_size: the voxel in the cloud's units (> 0).
        config: ``normal_radius_factor`` and ``normal_max_nn`` (default ``RegistrationConfig()``).
        name: the cloud's name in error messages.

    Returns:
        A PointSet of M points (M, 3) float64 with unit normals (M, 3) and the cloud's viewpoint.

    Raises:
        InvalidPointCloudError: a bad cloud. InvalidArgumentError: a bad voxel;
        TooFewPointsError (an InvalidArgumentError) for one that leaves fewer than 16 points.
    """
    ps = as_point_set(cloud, name=name, min_points=MIN_CLOUD_POINTS)
    voxel = check_positive("voxel_size", voxel_size)
    down = _downsample_with_normals(ps, voxel, config or RegistrationConfig())
    if len(down) < MIN_CLOUD_POINTS:
        raise TooFewPointsError(voxel, len(down), len(ps), name)
    return down


def _downsample_with_normals(ps: PointSet, voxel: float, cfg: RegistrationConfig) -> PointSet:
    pcd = to_legacy_point_cloud(ps.points, ps.normals).voxel_down_sample(voxel)
    points = np.asarray(pcd.points).copy()
    if ps.normals is not None:
        normals = np.asarray(pcd.normals).copy()
        length = np.linalg.norm(normals, axis=1)
        if (length > 1e-6).all():
            return PointSet(points, normals / length[:, None], ps.viewpoint)
    return PointSet(points, estimate_normals(points, radius=cfg.normal_radius_factor * voxel, max_nn=cfg.normal_max_nn), ps.viewpoint)


def check_describe_options(features, min_score: float | None, anchor: str) -> None:
    """Refuse ``min_score`` / ``anchor`` values :func:`describe_cloud` cannot honour for ``features``
    (``"fpfh"`` or an extractor): an anchor other than "seeds" / "keypoints", a ``min_score``
    outside [0, 1), and either of them with FPFH, which has no score and no keypoints."""
    if anchor not in ("seeds", "keypoints"):
        raise InvalidArgumentError(f"anchor must be 'seeds' or 'keypoints', got {anchor!r}")
    if min_score is not None and not 0 <= min_score < 1:
        raise InvalidArgumentError(f"min_score must lie in [0, 1), got {min_score}")
    if isinstance(features, str) and features == "fpfh" and (min_score is not None or anchor != "seeds"):
        raise InvalidArgumentError("min_score and anchor='keypoints' apply to Graphite only: FPFH has no score and no keypoints")


def pick_seeds(ps: PointSet, features: GraphiteExtractor | str, *, config: RegistrationConfig | None = None,
               seed: int = 0, scale: int = 1) -> np.ndarray:
    """The points of a prepared cloud ``register`` describes: the extractor's ``num_seeds`` by its
    ``seed_method``, or ``config.num_seeds`` farthest points for ``"fpfh"`` (every point of a
    smaller cloud), times ``scale``; ``seed`` seeds the choice. Returns (S,) int64 indices into ``ps.points``."""
    if isinstance(features, str):
        count, method = (config or RegistrationConfig()).num_seeds, "fps"
    else:
        count, method = features.options.num_seeds, features.options.seed_method
    return select_seeds(ps.points, None, default_count=count * int(scale), method=method, rng_seed=seed)


def describe_cloud(ps: PointSet, seeds: np.ndarray, *, features: GraphiteExtractor | str, voxel_size: float,
                   config: RegistrationConfig | None = None, min_score: float | None = None, anchor: str = "seeds",
                   viewpoint=None, progress: Callable[[int, int], None] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Describe the seeds of a prepared cloud, with Graphite or with Open3D FPFH.

    Args:
        ps: a cloud from :func:`prepare_cloud` (N points with unit normals).
        seeds: (S,) int indices of the points to describe (e.g. from
            :func:`~graphite_features.patches.select_seeds`).
        features: a :class:`~graphite_features.GraphiteExtractor` (used as configured) or
            ``"fpfh"`` (radius ``config.fpfh_radius_factor * voxel_size``, ``fpfh_max_nn``).
        voxel_size: the voxel ``ps`` was prepared with, in its units.
        config: FPFH's factors (default ``RegistrationConfig()``).
        min_score: Graphite only: keep the patches whose score exceeds it (in [0, 1)).
        anchor: Graphite only: a descriptor stands for its seed ("seeds") or for its patch's
            keypoint ("keypoints").
        viewpoint: the sensor position (3,) in ``ps``'s coordinates, or None. Graphite: patch
            frames face it (None: the extractor's rule, :meth:`GraphiteExtractor.viewpoint_for`).
            FPFH: normals are flipped to face it first (None: as they are).
        progress: optional ``progress(done, total)``, called as patches are described.

    Returns:
        Descriptors (S', D) (float32 Graphite, D = 32; float64 FPFH, D = 33) and the cloud index
        (S',) int64 of the point each one stands for (S' = S unless ``min_score`` drops some).
    """
    if isinstance(features, str) and features != "fpfh":
        raise InvalidArgumentError(f"features must be a GraphiteExtractor or 'fpfh', got {features!r}")
    check_describe_options(features, min_score, anchor)
    if isinstance(features, str):
        return _describe_fpfh(ps, seeds, voxel_size, config or RegistrationConfig(), viewpoint, progress)
    # Seed-anchored matching without a score filter needs no keypoint branch.
    result = features.describe(ps, seeds, keypoints=anchor == "keypoints" or min_score is not None, progress=progress,
                               viewpoint=viewpoint)
    keep = np.ones(len(seeds), dtype=bool) if min_score is None else result.scores > min_score
    where = result.keypoint_indices if anchor == "keypoints" else result.seeds
    return result.descriptors[keep], where[keep]


def _describe_fpfh(ps: PointSet, seeds: np.ndarray, voxel: float, cfg: RegistrationConfig, viewpoint,
                   progress) -> tuple[np.ndarray, np.ndarray]:
    if progress is not None:
        progress(0, len(seeds))
    normals = ps.normals if viewpoint is None else orient_normals(ps.points, ps.normals, viewpoint)
    fpfh = reg.compute_fpfh_feature(to_legacy_point_cloud(ps.points, normals), o3d.geometry.KDTreeSearchParamHybrid(
        radius=cfg.fpfh_radius_factor * voxel, max_nn=cfg.fpfh_max_nn))
    if progress is not None:
        progress(len(seeds), len(seeds))
    return np.asarray(fpfh.data).T[seeds], np.asarray(seeds)


def match_correspondences(source_descriptors: np.ndarray, source_indices: np.ndarray, target_descriptors: np.ndarray,
                          target_indices: np.ndarray, *, mutual: bool = True) -> np.ndarray:
    """Nearest-neighbour descriptor matches as point correspondences for RANSAC.

    With ``mutual``, fewer than 3 mutual matches fall back to the one-way matches, with a
    GraphiteWarning saying so (RANSAC cannot start from fewer than 3).

    Args:
        source_descriptors, target_descriptors: (S, D) and (T, D) descriptors.
        source_indices, target_indices: (S,) and (T,) cloud index of the point each descriptor
            stands for (the second output of :func:`describe_cloud`).
        mutual: keep only pairs that are each other's nearest neighbour.

    Returns:
        (K, 2) int32 rows (source point index, target point index), K >= 3.

    Raises:
        RegistrationFailed: fewer than 3 descriptors on a side, or fewer than 3 matches.
    """
    if len(source_descriptors) < MIN_CORRESPONDENCES or len(target_descriptors) < MIN_CORRESPONDENCES:
        raise RegistrationFailed(f"{len(source_descriptors)} source and {len(target_descriptors)} target descriptors "
                                 f"({MIN_CORRESPONDENCES} needed in each)")
    pairs = match(source_descriptors, target_descriptors, mutual=mutual)
    if len(pairs) < MIN_CORRESPONDENCES and mutual:
        warnings.warn(f"only {len(pairs)} mutual matches; using one-way matches instead", GraphiteWarning, stacklevel=2)
        pairs = match(source_descriptors, target_descriptors, mutual=False)
    if len(pairs) < MIN_CORRESPONDENCES:
        raise RegistrationFailed(f"{len(pairs)} correspondences ({MIN_CORRESPONDENCES} needed)")
    return np.ascontiguousarray(np.stack([source_indices[pairs[:, 0]], target_indices[pairs[:, 1]]], axis=1), dtype=np.int32)


def candidate_correspondences(source_descriptors: np.ndarray, source_indices: np.ndarray, target_descriptors: np.ndarray,
                              target_indices: np.ndarray, *, k: int = 1) -> np.ndarray:
    """Several candidate matches per descriptor as point correspondences, best first, for :func:`solve_consensus`.

    Args:
        source_descriptors, target_descriptors, source_indices, target_indices: as
            :func:`match_correspondences`.
        k: the k nearest target descriptors of every source descriptor and the k nearest source
            descriptors of every target descriptor (:func:`~graphite_features.matching.match_candidates`).

    Returns:
        (K, 2) int32 rows (source point index, target point index): the mutual nearest neighbours
        first, then the rest by increasing descriptor distance.

    Raises:
        RegistrationFailed: fewer than 3 descriptors on a side.
        InvalidArgumentError: indices that are not one integer per descriptor, or as
            :func:`~graphite_features.matching.match_candidates`.
    """
    for name, desc, idx in (("source", source_descriptors, source_indices), ("target", target_descriptors, target_indices)):
        idx = np.asarray(idx)
        if idx.shape != (len(desc),) or not (np.issubdtype(idx.dtype, np.integer) or idx.size == 0):
            raise InvalidArgumentError(f"{name}_indices must be one integer index per descriptor ({len(desc)}), got shape "
                                       f"{idx.shape} of {idx.dtype}")
    if len(source_descriptors) < MIN_CORRESPONDENCES or len(target_descriptors) < MIN_CORRESPONDENCES:
        raise RegistrationFailed(f"{len(source_descriptors)} source and {len(target_descriptors)} target descriptors "
                                 f"({MIN_CORRESPONDENCES} needed in each)")
    source_indices, target_indices = np.asarray(source_indices), np.asarray(target_indices)
    pairs = match_candidates(source_descriptors, target_descriptors, k)
    return np.ascontiguousarray(np.stack([source_indices[pairs[:, 0]], target_indices[pairs[:, 1]]], axis=1), dtype=np.int32)


def match_support(source, target, correspondences: np.ndarray, transformation, distance: float) -> int:
    """How many correspondences (K, 2) the pose (4, 4) brings within ``distance``: its inlier support.

    Args:
        source, target: prepared PointSets, legacy Open3D clouds or (N, 3) arrays.
        correspondences: (K, 2) int (source point index, target point index).
        transformation: (4, 4) pose mapping source into target.
        distance: inlier distance in the clouds' units.

    Raises:
        InvalidArgumentError: correspondences that are not (K, 2) integer indices into the clouds,
            a transformation that is not a finite (4, 4) matrix, a distance that is not positive.
    """
    src, tgt = _points(source), _points(target)
    corres = _check_correspondences(correspondences, len(src), len(tgt))
    pose = check_transformation(transformation)
    distance = check_positive("distance", distance)
    moved = src[corres[:, 0]] @ pose[:3, :3].T + pose[:3, 3]
    return int((np.linalg.norm(moved - tgt[corres[:, 1]], axis=1) < distance).sum())


def solve_consensus(source, target, correspondences: np.ndarray, distance: float, *, viewpoints=(None, None),
                    priors=None) -> ConsensusResult:
    """The pose with the most inliers among candidate correspondences, checked against the sensors' free space.

    :func:`~graphite_features.consensus.consensus_pose` on the correspondences' points: a
    hypothesis per seed correspondence of the first :data:`~graphite_features.consensus.MAX_POOL`
    rows, plus ``priors``; the best few refitted; the one with most inliers within ``distance``
    wins, passing over those that put more than a tenth of either cloud in front of the other
    sensor's surfaces when both sensors are given (:class:`~graphite_features.consensus.FreeSpace`).

    Args:
        source, target: prepared PointSets, legacy Open3D clouds or (N, 3) arrays.
        correspondences: (K, 2) int (source point index, target point index), K >= 3, best first
            (as :func:`candidate_correspondences` orders them).
        distance: compatibility and inlier distance in the clouds' units.
        viewpoints: (source's, target's) sensor position (3,) in each cloud's frame, or None; the
            free-space check needs both.
        priors: optional (P, 4, 4) poses that compete with the hypotheses.

    Returns:
        :class:`~graphite_features.consensus.ConsensusResult` (transformation, inliers over the
        K rows, support).

    Raises:
        RegistrationFailed: fewer than 3 correspondences.
        InvalidArgumentError: correspondences that are not (K, 2) integer indices into the clouds,
            a distance that is not positive, viewpoints that are not a pair of (3,) positions or
            None, priors that are not (P, 4, 4).
    """
    src, tgt = _points(source), _points(target)
    corres = _check_correspondences(correspondences, len(src), len(tgt))
    if len(corres) < MIN_CORRESPONDENCES:
        raise RegistrationFailed(f"{len(corres)} correspondences ({MIN_CORRESPONDENCES} needed)")
    distance = check_positive("distance", distance)
    if not isinstance(viewpoints, (tuple, list)) or len(viewpoints) != 2:
        raise InvalidArgumentError(f"viewpoints must be a pair (source's, target's), got {viewpoints!r}")
    sensors = [None if v is None else check_viewpoint(v, f"viewpoints[{k}]") for k, v in enumerate(viewpoints)]
    if priors is not None:
        priors = check_transformation(priors, "priors", batched=True)
    free = None
    if sensors[0] is not None and sensors[1] is not None:
        free = FreeSpace(src, sensors[0], tgt, sensors[1], cell=distance / 2, margin=distance)
    return consensus_pose(src[corres[:, 0]], tgt[corres[:, 1]], distance, priors=priors, free_space=free)


def _check_correspondences(correspondences, source_count: int, target_count: int) -> np.ndarray:
    """``correspondences`` as a (K, 2) integer array of indices into the source and the target, else InvalidArgumentError."""
    corres = np.asarray(correspondences)
    if corres.ndim != 2 or corres.shape[1] != 2 or not (np.issubdtype(corres.dtype, np.integer) or corres.size == 0):
        raise InvalidArgumentError(f"correspondences must be (K, 2) integer point indices, got shape {corres.shape} "
                                   f"of {corres.dtype}")
    corres = corres.astype(np.int64)
    if len(corres) and (corres.min() < 0 or corres[:, 0].max() >= source_count or corres[:, 1].max() >= target_count):
        raise InvalidArgumentError(f"correspondences index past the clouds ({source_count} source and {target_count} "
                                   "target points)")
    return corres


def filter_consistent(source, target, correspondences: np.ndarray, distance: float, *, seed: int = 0) -> np.ndarray:
    """The correspondences that the best-supported pose of the spatial-consistency filter explains.

    :func:`~graphite_features.consistency.consistent_correspondences` fits a pose to a consensus set
    of mutually compatible correspondences around each of a few seed correspondences and keeps the
    pose with the most inliers; the rows within ``distance`` of it are returned for
    :func:`solve_ransac`. ``register`` runs it unless ``RegistrationConfig.consistency_filter`` is off.

    Args:
        source, target: prepared PointSets, legacy Open3D clouds or (N, 3) arrays.
        correspondences: (K, 2) int (source point index, target point index), K >= 3.
        distance: compatibility and inlier distance in the clouds' units.
        seed: seeds the subsample of a set larger than
            :data:`~graphite_features.consistency.MAX_CORRESPONDENCES`.

    Returns:
        (K', 2) int32 rows of ``correspondences``; all K of them when fewer than 3 are consistent.
    """
    corres = np.asarray(correspondences)
    src, tgt = _points(source), _points(target)
    if len(corres) < MIN_CORRESPONDENCES:
        raise RegistrationFailed(f"{len(corres)} correspondences ({MIN_CORRESPONDENCES} needed)")
    keep = consistent_correspondences(src[corres[:, 0]], tgt[corres[:, 1]], check_positive("distance", distance),
                                      seed=seed).inliers
    chosen = corres[keep] if keep.sum() >= MIN_CORRESPONDENCES else corres
    return np.ascontiguousarray(chosen, dtype=np.int32)


def _points(cloud) -> np.ndarray:
    if isinstance(cloud, PointSet):
        return cloud.points
    if isinstance(cloud, o3d.geometry.PointCloud):
        return np.asarray(cloud.points)
    return np.asarray(cloud, dtype=np.float64)


def _legacy(cloud) -> o3d.geometry.PointCloud:
    if isinstance(cloud, o3d.geometry.PointCloud):
        return cloud
    if isinstance(cloud, PointSet):
        return to_legacy_point_cloud(cloud.points, cloud.normals)
    return to_legacy_point_cloud(np.asarray(cloud, dtype=np.float64))


def solve_ransac(source, target, correspondences: np.ndarray, distance: float, *,
                 config: RegistrationConfig | None = None, seed: int = 0) -> reg.RegistrationResult:
    """Open3D ``registration_ransac_based_on_correspondence`` with ``register``'s checkers.

    Point-to-point estimation without scaling from 3 correspondences at a time, edge-length
    (``config.edge_length_similarity``) and distance (``distance``) checkers, at most
    ``config.max_iteration`` iterations at ``config.confidence``; seeded and single-threaded so
    the same inputs give the same pose (:func:`reproducible_open3d`). With
    ``config.ransac_evaluation_points`` a count, hypotheses are scored on a subsample of the source
    (:func:`ransac_evaluation_cloud`) and the returned result is scored on the whole source.

    Args:
        source, target: prepared PointSets, legacy Open3D clouds or (N, 3) arrays.
        correspondences: (K, 2) int (source point index, target point index).
        distance: inlier distance in the clouds' units.
        config: RANSAC's settings (default ``RegistrationConfig()``).
        seed: seeds Open3D's RNG and the evaluation subsample.

    Returns:
        Open3D's ``RegistrationResult`` (transformation maps source into target; fitness,
        inlier_rmse and correspondence_set over the whole source).
    """
    cfg = config or RegistrationConfig()
    checkers = [reg.CorrespondenceCheckerBasedOnEdgeLength(cfg.edge_length_similarity),
                reg.CorrespondenceCheckerBasedOnDistance(distance)]
    corres = np.ascontiguousarray(correspondences, dtype=np.int32)
    full_source, legacy_target = _legacy(source), _legacy(target)
    scored, corres = ransac_evaluation_cloud(full_source, corres, cfg.ransac_evaluation_points, seed=seed)
    with reproducible_open3d(seed):
        result = reg.registration_ransac_based_on_correspondence(
            scored, legacy_target, o3d.utility.Vector2iVector(corres), distance,
            reg.TransformationEstimationPointToPoint(False), MIN_CORRESPONDENCES, checkers,
            reg.RANSACConvergenceCriteria(cfg.max_iteration, cfg.confidence))
        if scored is full_source:
            return result
        return reg.evaluate_registration(full_source, legacy_target, distance, result.transformation)


def ransac_evaluation_cloud(source: o3d.geometry.PointCloud, correspondences: np.ndarray, count: int | str, *,
                            seed: int = 0) -> tuple[o3d.geometry.PointCloud, np.ndarray]:
    """The source points RANSAC scores its hypotheses on, and the correspondences re-indexed into them.

    Open3D scores every hypothesis by the share of source points within the inlier distance of
    the target, so its cost per hypothesis is one nearest-neighbour query per source point. On
    ``count`` points the same share is estimated from a sample: the correspondences' own source
    points (they must be there to be indexed) followed by ``count`` others drawn uniformly without
    replacement.

    Args:
        source: the legacy source cloud of N points.
        correspondences: (K, 2) int32 (source index, target index).
        count: points drawn besides the correspondences' own; ``"all"`` (or at least what is
            left): ``source`` and ``correspondences`` unchanged.
        seed: seeds the draw.

    Returns:
        (cloud, (K, 2) int32 correspondences whose source column indexes that cloud).
    """
    if count == EVERY_POINT:
        return source, correspondences
    points = np.asarray(source.points)
    used, column = np.unique(correspondences[:, 0], return_inverse=True)
    if count >= len(points) - len(used):
        return source, correspondences
    others = np.setdiff1d(np.arange(len(points)), used, assume_unique=True)
    drawn = np.sort(np.random.default_rng(seed).choice(others, size=count, replace=False))
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[np.concatenate([used, drawn])]))
    remapped = np.stack([column.reshape(-1), correspondences[:, 1]], axis=1)
    return cloud, np.ascontiguousarray(remapped, dtype=np.int32)


def refine_icp(source, target, transformation, distance: float, *, seed: int = 0,
               max_points: int | str = EVERY_POINT) -> reg.RegistrationResult:
    """Point-to-plane ICP from ``transformation`` (50 iterations at most), as ``register`` refines.

    Args:
        source, target: prepared PointSets or legacy Open3D clouds; the target needs normals.
        transformation: (4, 4) initial pose mapping source into target.
        distance: correspondence distance in the clouds' units.
        seed: seeds Open3D's RNG (ICP runs single-threaded, so results repeat exactly) and the subsample.
        max_points: ICP iterates on at most this many source points drawn at random (seeded), each
            iteration's cost being a nearest-neighbour query per source point; the result is then
            scored on the whole source. ``"all"`` (default): every point, as Open3D does.

    Returns:
        Open3D's ``RegistrationResult`` (fitness, inlier_rmse and correspondence_set over the whole source).
    """
    full_source, legacy_target = _legacy(source), _legacy(target)
    pose = np.asarray(transformation, dtype=np.float64)
    points = np.asarray(full_source.points)
    subsample = max_points != EVERY_POINT and len(points) > max_points
    iterated = full_source
    if subsample:
        drawn = np.sort(np.random.default_rng(seed).choice(len(points), size=int(max_points), replace=False))
        iterated = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[drawn]))
    with reproducible_open3d(seed):
        result = reg.registration_icp(iterated, legacy_target, distance, pose, reg.TransformationEstimationPointToPlane(),
                                      reg.ICPConvergenceCriteria(max_iteration=ICP_MAX_ITERATION))
        if not subsample:
            return result
        return reg.evaluate_registration(full_source, legacy_target, distance, result.transformation)
