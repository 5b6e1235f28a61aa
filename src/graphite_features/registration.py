"""``register``: describe, match, Open3D correspondence RANSAC, then point-to-plane ICP.

The same solver runs on Graphite or on Open3D FPFH features, so the two compare on equal terms.
"""

from __future__ import annotations

import contextlib
import warnings

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from .config import RegistrationConfig
from .errors import GraphiteWarning, InvalidArgumentError, check_positive, check_positive_int
from .extractor import MIN_CLOUD_POINTS, GraphiteExtractor
from .io.conversion import PointSet, as_point_set, estimate_normals, to_legacy_point_cloud
from .matching import match
from .patches import select_seeds
from .threads import limit_threads, resolve_num_threads

reg = o3d.pipelines.registration

FEATURE_KINDS = ("graphite", "fpfh")
#: The estimated voxel size is at least the cloud's extent divided by this (YOHO's 2.5 cm per 3 m rule).
VOXELS_PER_EXTENT = 120.0


def estimate_voxel_size(points: np.ndarray) -> float:
    """Voxel size for ``register`` from the point spacing: max(spacing, extent / 120).

    The spacing is 1 / sqrt(surface density), with the density taken from the median distance
    r8 to the 8th neighbour (8 points in a disc of radius r8): spacing = r8 * sqrt(pi / 8). It
    equals the grid step of an already voxelised scan (within about 10 %) and the mean spacing
    of a randomly sampled surface, where the plain nearest-neighbour distance is only half of it.

    Args:
        points: (N, 3) float64 cloud, N >= 9.

    Returns:
        Voxel size in the cloud's units (> 0).
    """
    sample = points if len(points) <= 20_000 else points[np.random.default_rng(0).choice(len(points), 20_000, replace=False)]
    dist, _ = cKDTree(points).query(sample, k=min(9, len(points)))
    spacing = float(np.median(dist[:, -1])) * np.sqrt(np.pi / 8.0)
    extent = float(np.linalg.norm(np.ptp(points, axis=0)))
    voxel = max(spacing, extent / VOXELS_PER_EXTENT)
    if not voxel > 0:
        raise InvalidArgumentError("cannot estimate voxel_size: the cloud has all points identical; pass voxel_size")
    return voxel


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


def downsample_with_normals(ps: PointSet, voxel: float, cfg: RegistrationConfig) -> PointSet:
    """Voxel-downsample (averaging normals if any) and make sure the result has unit normals."""
    pcd = to_legacy_point_cloud(ps.points, ps.normals).voxel_down_sample(voxel)
    points = np.asarray(pcd.points).copy()
    if ps.normals is not None:
        normals = np.asarray(pcd.normals).copy()
        length = np.linalg.norm(normals, axis=1)
        if (length > 1e-6).all():
            return PointSet(points, normals / length[:, None])
    return PointSet(points, estimate_normals(points, radius=cfg.normal_radius_factor * voxel, max_nn=cfg.normal_max_nn))


def describe_for_matching(ps: PointSet, seeds: np.ndarray, *, features: str, extractor: GraphiteExtractor | None,
                          voxel: float, config: RegistrationConfig | None = None, min_score: float | None = None,
                          anchor: str = "seeds") -> tuple[np.ndarray, np.ndarray]:
    """The description step of :func:`register`, for code that scores matches without RANSAC.

    Args:
        ps: a cloud prepared by :func:`downsample_with_normals` (N points with normals).
        seeds: (S,) int64 indices of the points to describe.
        features: "graphite" (with ``extractor``) or "fpfh" (radius ``fpfh_radius_factor * voxel``).
        voxel: the voxel size in the cloud's units. config: the factors (default RegistrationConfig()).
        min_score: keep only Graphite patches whose score exceeds it. anchor: "seeds" or "keypoints".

    Returns:
        Descriptors (S', D) float and the cloud index (S',) int64 of the point each one stands for.
    """
    cfg = config or RegistrationConfig()
    if features == "fpfh":
        pcd = to_legacy_point_cloud(ps.points, ps.normals)
        fpfh = reg.compute_fpfh_feature(pcd, o3d.geometry.KDTreeSearchParamHybrid(
            radius=cfg.fpfh_radius_factor * voxel, max_nn=cfg.fpfh_max_nn))
        return np.asarray(fpfh.data).T[seeds], seeds
    # Seed-anchored matching without a score filter needs no keypoint branch.
    result = extractor.describe(ps, seeds, keypoints=anchor == "keypoints" or min_score is not None)
    keep = np.ones(len(seeds), dtype=bool) if min_score is None else result.scores > min_score
    where = result.keypoint_indices if anchor == "keypoints" else result.seeds
    return result.descriptors[keep], where[keep]


def _failed_result(message: str) -> reg.RegistrationResult:
    warnings.warn(message, GraphiteWarning, stacklevel=3)
    return reg.RegistrationResult()  # identity, fitness 0: the documented failure signal


def register(
    source,
    target,
    voxel_size: float | None = None,
    *,
    features: str = "graphite",
    extractor: GraphiteExtractor | None = None,
    weights=None,
    icp: bool = True,
    seed: int | None = None,
    mutual_filter: bool = True,
    min_score: float | None = None,
    num_seeds: int | None = None,
    max_correspondence_distance: float | None = None,
    config: RegistrationConfig | None = None,
    anchor: str = "seeds",
    num_threads: int | None = None,
) -> reg.RegistrationResult:
    """Register ``source`` onto ``target``: the returned transformation maps source into target.

    Pipeline: voxel-downsample both clouds, estimate normals, pick seeds, describe them
    (Graphite or FPFH), match descriptors (mutual nearest neighbours, optionally only patches
    with score > ``min_score``), Open3D ``registration_ransac_based_on_correspondence`` with
    edge-length and distance checkers, then point-to-plane ICP on the downsampled clouds.

    Args:
        source, target: any supported clouds (not modified).
        voxel_size: downsampling voxel in the clouds' units; None estimates it with
            :func:`estimate_voxel_size` from the source. RANSAC and ICP distances (and the
            default extractor's patch radius) are multiples of it (see
            :class:`~graphite_features.config.RegistrationConfig`).
        features: "graphite" or "fpfh".
        extractor: the Graphite extractor to use, honoured as configured: its patch radius, patch
            size, ``num_seeds`` and ``seed_method``. Default: the bundled (or ``weights``) network
            with a patch radius of ``patch_radius_factor * voxel_size`` (10 voxels), 2000
            farthest-point seeds (``graphite_num_seeds``). Not used with ``features="fpfh"``.
        weights: weights file for the default extractor (not with ``extractor``).
        icp: refine with point-to-plane ICP.
        seed: seeds the seed selection and RANSAC (default: the extractor's ``seed``, else 0).
            Results are repeatable for a given seed: RANSAC runs single-threaded with Open3D's
            RNG seeded (see :func:`reproducible_open3d`).
        mutual_filter: keep only mutual nearest-neighbour matches (never silently dropped).
        min_score: keep only Graphite patches whose score exceeds it (the paper uses 0.2).
        num_seeds: patches per cloud; overrides the extractor's ``num_seeds`` (FPFH: default 5000;
            every point of a smaller cloud).
        max_correspondence_distance: RANSAC inlier distance (default 1.5 voxel).
        config: other defaults.
        anchor: where a Graphite correspondence is placed: "seeds" (the patch centre the
            descriptor describes; default, the more accurate on our benchmarks) or "keypoints"
            (the node with the largest keypoint value in the patch).
        num_threads: CPU threads for torch and Open3D during the call; None (default) takes the
            extractor's ``num_threads`` if it has one, else the cores not kept busy by other
            processes when the call starts (at most ``torch.get_num_threads()``). The caller's
            torch and Open3D settings are restored afterwards; the result does not depend on it.

    Returns:
        ``open3d.pipelines.registration.RegistrationResult``; ``fitness`` is the share of
        downsampled source points with a target point within the ICP distance. A failed
        registration (too few matches) returns the identity with fitness 0 and a GraphiteWarning,
        never an exception: check ``result.fitness``.

    Raises:
        InvalidPointCloudError: a cloud is empty, too small, non-finite or malformed.
        InvalidArgumentError: bad options.
    """
    cfg = config or RegistrationConfig()
    if features not in FEATURE_KINDS:
        raise InvalidArgumentError(f"features must be one of {FEATURE_KINDS}, got {features!r}")
    if extractor is not None and weights is not None:
        raise InvalidArgumentError("give extractor or weights, not both (the extractor carries its own weights)")
    if anchor not in ("seeds", "keypoints"):
        raise InvalidArgumentError(f"anchor must be 'seeds' or 'keypoints', got {anchor!r}")
    if min_score is not None and not 0 <= min_score < 1:
        raise InvalidArgumentError(f"min_score must lie in [0, 1), got {min_score}")
    src = as_point_set(source, name="source", min_points=MIN_CLOUD_POINTS)
    tgt = as_point_set(target, name="target", min_points=MIN_CLOUD_POINTS)
    voxel = estimate_voxel_size(src.points) if voxel_size is None else check_positive("voxel_size", voxel_size)
    dist = cfg.ransac_distance_factor * voxel if max_correspondence_distance is None else check_positive(
        "max_correspondence_distance", max_correspondence_distance)
    if num_threads is None and extractor is not None:
        num_threads = extractor.num_threads
    threads = resolve_num_threads(num_threads)
    with limit_threads(threads, open3d=True):
        src_d, tgt_d = downsample_with_normals(src, voxel, cfg), downsample_with_normals(tgt, voxel, cfg)
        for name, d in (("source", src_d), ("target", tgt_d)):
            if len(d) < MIN_CLOUD_POINTS:
                raise InvalidArgumentError(
                    f"voxel_size={voxel:g} leaves only {len(d)} points of the {name}; use a smaller voxel_size")
        seed_count, seed_method = cfg.num_seeds, "fps"
        if features == "graphite":
            if extractor is None:
                extractor = GraphiteExtractor(weights, patch_radius=cfg.patch_radius_factor * voxel,
                                              num_seeds=cfg.graphite_num_seeds, num_threads=threads)
            elif extractor.num_threads != threads:  # its calls run on the count decided here
                extractor = extractor.replace(num_threads=threads)
            seed_count, seed_method = extractor.num_seeds, extractor.seed_method
            seed = extractor.seed if seed is None else seed
        seed = 0 if seed is None else int(seed)
        if num_seeds is not None:
            seed_count = check_positive_int("num_seeds", num_seeds)

        seeds_s = select_seeds(src_d.points, None, default_count=seed_count, method=seed_method, rng_seed=seed)
        seeds_t = select_seeds(tgt_d.points, None, default_count=seed_count, method=seed_method, rng_seed=seed + 1)
        common = dict(features=features, extractor=extractor, voxel=voxel, config=cfg, min_score=min_score, anchor=anchor)
        desc_s, kp_s = describe_for_matching(src_d, seeds_s, **common)
        desc_t, kp_t = describe_for_matching(tgt_d, seeds_t, **common)
        if len(desc_s) < 3 or len(desc_t) < 3:
            return _failed_result(f"registration failed: only {len(desc_s)}/{len(desc_t)} patches passed min_score={min_score}")
        pairs = match(desc_s, desc_t, mutual=mutual_filter)
        if len(pairs) < 3 and mutual_filter:
            warnings.warn(f"only {len(pairs)} mutual matches; using one-way matches instead", GraphiteWarning, stacklevel=2)
            pairs = match(desc_s, desc_t, mutual=False)
        if len(pairs) < 3:
            return _failed_result(f"registration failed: {len(pairs)} correspondences (3 needed)")
        corres = np.ascontiguousarray(np.stack([kp_s[pairs[:, 0]], kp_t[pairs[:, 1]]], axis=1), dtype=np.int32)

        src_pcd = to_legacy_point_cloud(src_d.points, src_d.normals)
        tgt_pcd = to_legacy_point_cloud(tgt_d.points, tgt_d.normals)
        checkers = [reg.CorrespondenceCheckerBasedOnEdgeLength(cfg.edge_length_similarity),
                    reg.CorrespondenceCheckerBasedOnDistance(dist)]
        with reproducible_open3d(seed):
            result = reg.registration_ransac_based_on_correspondence(
                src_pcd, tgt_pcd, o3d.utility.Vector2iVector(corres), dist,
                reg.TransformationEstimationPointToPoint(False), 3, checkers,
                reg.RANSACConvergenceCriteria(cfg.max_iteration, cfg.confidence))
        if icp:
            with reproducible_open3d(seed):
                result = reg.registration_icp(
                    src_pcd, tgt_pcd, cfg.icp_distance_factor * voxel, result.transformation,
                    reg.TransformationEstimationPointToPlane(), reg.ICPConvergenceCriteria(max_iteration=50))
        return result
