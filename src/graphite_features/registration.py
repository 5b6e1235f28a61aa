"""``register``: describe, match, Open3D correspondence RANSAC, then point-to-plane ICP.

The same solver runs on Graphite or on Open3D FPFH features, so the two compare on equal terms.
"""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Callable

import numpy as np
import open3d as o3d

from .assessment import is_unregistered
from .config import RegistrationConfig
from .device import resolve_device
from .errors import GraphiteWarning, InvalidArgumentError, check_positive, check_positive_int, check_viewpoint
from .extractor import MIN_CLOUD_POINTS, GraphiteExtractor
from .io.conversion import PointSet, as_point_set, estimate_normals, orient_normals, to_legacy_point_cloud
from .matching import match
from .patches import point_spacing, select_seeds
from .threads import limit_threads, resolve_num_threads

reg = o3d.pipelines.registration

FEATURE_KINDS = ("graphite", "fpfh")
#: The estimated voxel size is at least the cloud's extent divided by this (YOHO's 2.5 cm per 3 m rule).
VOXELS_PER_EXTENT = 120.0
#: A voxel_size this many times below a cloud's point spacing is refused, and one this many times
#: above its estimated voxel size draws a warning: both are the signature of a unit mistake.
UNIT_MISMATCH_FACTOR = 10.0

#: ``progress(stage, done, total)`` of :func:`register`.
Progress = Callable[[str, int, int], None]


def _spacing_and_estimate(points: np.ndarray) -> tuple[float, float]:
    """(point spacing, estimated voxel size) of an (N, 3) cloud, N >= 2, in its units."""
    spacing = point_spacing(points)
    extent = float(np.linalg.norm(np.ptp(points, axis=0)))
    return spacing, max(spacing, extent / VOXELS_PER_EXTENT)


def estimate_voxel_size(pcd) -> float:
    """Voxel size for ``register`` from the point spacing: max(spacing, extent / 120).

    The spacing is :func:`~graphite_features.patches.point_spacing` (1 / sqrt(surface density)):
    it equals the grid step of an already voxelised scan (within about 10 %) and the mean spacing
    of a randomly sampled surface; the extent term keeps very dense scans from being described
    at a needlessly fine scale.

    Args:
        pcd: any supported cloud (at least 2 points; not modified).

    Returns:
        Voxel size in the cloud's units (> 0).

    Raises:
        InvalidPointCloudError: a bad cloud. InvalidArgumentError: all points identical.
    """
    return _estimate_voxel(as_point_set(pcd, min_points=2).points)


def _estimate_voxel(points: np.ndarray) -> float:
    voxel = _spacing_and_estimate(points)[1]
    if not voxel > 0:
        raise InvalidArgumentError("cannot estimate voxel_size: the cloud has all points identical; pass voxel_size")
    return voxel


def _check_voxel_units(voxel: float, given: bool, clouds: dict[str, np.ndarray]) -> None:
    """Refuse a voxel far below a cloud's point spacing; warn for one far above its estimate.

    A voxel under a tenth of the spacing cannot work: downsampling keeps every point, patches
    and FPFH balls hold only their centre and ICP finds no neighbours.
    """
    what = f"voxel_size={voxel:g}" + ("" if given else " (estimated from the source)")
    for name, points in clouds.items():
        spacing, estimate = _spacing_and_estimate(points)
        if voxel * UNIT_MISMATCH_FACTOR < spacing:
            raise InvalidArgumentError(
                f"{what} is {spacing / voxel:.3g}x smaller than the {name}'s point spacing {spacing:.3g}: are the clouds "
                f"in other units (mm vs m)? Use voxel_size=None (no --voxel-size) to estimate it (the {name} suggests {estimate:.3g})")
        if voxel > UNIT_MISMATCH_FACTOR * estimate:
            warnings.warn(
                f"{what} is {voxel / estimate:.3g}x the {name}'s estimated voxel size {estimate:.3g}: are the clouds in "
                f"the units of voxel_size{'' if given else ' and in the same units'}?", GraphiteWarning, stacklevel=3)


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
            return PointSet(points, normals / length[:, None], ps.viewpoint)
    return PointSet(points, estimate_normals(points, radius=cfg.normal_radius_factor * voxel, max_nn=cfg.normal_max_nn), ps.viewpoint)


def describe_for_matching(ps: PointSet, seeds: np.ndarray, *, features: str, extractor: GraphiteExtractor | None,
                          voxel: float, config: RegistrationConfig | None = None, min_score: float | None = None,
                          anchor: str = "seeds", progress: Callable[[int, int], None] | None = None,
                          viewpoint: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The description step of :func:`register`, for code that scores matches without RANSAC.

    Args:
        ps: a cloud prepared by :func:`downsample_with_normals` (N points with normals).
        seeds: (S,) int64 indices of the points to describe.
        features: "graphite" (with ``extractor``) or "fpfh" (radius ``fpfh_radius_factor * voxel``).
        voxel: the voxel size in the cloud's units. config: the factors (default RegistrationConfig()).
        min_score: keep only Graphite patches whose score exceeds it. anchor: "seeds" or "keypoints".
        progress: optional ``progress(done, total)``, called as patches are described.
        viewpoint: Graphite: the sensor position (3,) this cloud is described with (None: the
            extractor's rule, :meth:`GraphiteExtractor.viewpoint_for`). FPFH orients nothing here.

    Returns:
        Descriptors (S', D) float and the cloud index (S',) int64 of the point each one stands for.
    """
    cfg = config or RegistrationConfig()
    if features == "fpfh":
        if progress is not None:
            progress(0, len(seeds))
        pcd = to_legacy_point_cloud(ps.points, ps.normals)
        fpfh = reg.compute_fpfh_feature(pcd, o3d.geometry.KDTreeSearchParamHybrid(
            radius=cfg.fpfh_radius_factor * voxel, max_nn=cfg.fpfh_max_nn))
        if progress is not None:
            progress(len(seeds), len(seeds))
        return np.asarray(fpfh.data).T[seeds], seeds
    # Seed-anchored matching without a score filter needs no keypoint branch.
    result = extractor.describe(ps, seeds, keypoints=anchor == "keypoints" or min_score is not None, progress=progress,
                                viewpoint=viewpoint)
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
    progress: Progress | None = None,
    num_threads: int | None = None,
    device: str | None = None,
    viewpoint=None,
    source_viewpoint=None,
    target_viewpoint=None,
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
            :class:`~graphite_features.config.RegistrationConfig`). One more than 10x below a
            cloud's point spacing is refused as a unit mistake (mm vs m); one more than 10x above
            a cloud's estimated voxel size draws a GraphiteWarning.
        features: "graphite" or "fpfh".
        extractor: the Graphite extractor to use, honoured as configured: its patch radius, patch
            size, ``num_seeds`` and ``seed_method``. Default: the default model (or ``weights``)
            with its own patch radius in voxels of ``voxel_size`` and patch size (see
            :class:`~graphite_features.models.ModelSettings`; ``config.patch_radius_factor``
            overrides the radius), 2000 farthest-point seeds (``graphite_num_seeds``). Not used
            with ``features="fpfh"``.
        weights: a bundled model's name, a weights file or a GraphiteNet for the default extractor
            (not with ``extractor``).
        icp: refine with point-to-plane ICP.
        seed: seeds the seed selection and RANSAC (default: the extractor's ``seed``, else 0).
            Results are repeatable for a given seed: RANSAC runs single-threaded with Open3D's
            RNG seeded (see :func:`reproducible_open3d`).
        mutual_filter: keep only mutual nearest-neighbour matches. With fewer than 3 of them,
            ``register`` falls back to the one-way matches and says so with a GraphiteWarning.
        min_score: keep only Graphite patches whose score exceeds it (the paper uses 0.2); refused
            with ``features="fpfh"`` (FPFH has no score).
        num_seeds: patches per cloud; overrides the extractor's ``num_seeds`` (FPFH: default 5000;
            every point of a smaller cloud).
        max_correspondence_distance: RANSAC inlier distance (default 1.5 voxel).
        config: other defaults.
        anchor: where a Graphite correspondence is placed: "seeds" (the patch centre the
            descriptor describes; default, the more accurate on our benchmarks) or "keypoints"
            (the node with the largest keypoint value in the patch; refused with ``features="fpfh"``).
        progress: optional ``progress(stage, done, total)``, called as each stage advances:
            "describing source" and "describing target" (patches), "RANSAC" and "ICP" (0/1, 1/1).
        num_threads: CPU threads for torch and Open3D during the call; None (default) takes the
            extractor's ``num_threads`` if it has one, else the cores not kept busy by other
            processes when the call starts (at most ``torch.get_num_threads()``). The caller's
            torch and Open3D settings are restored afterwards; the result changes with it only by float rounding.
        device: where the default extractor's network runs: "cpu" (None, the default), "cuda",
            "cuda:N" or "auto". Ignored when ``extractor`` is given (it has its own device) and
            with ``features="fpfh"``.
        viewpoint: the sensor position (3,) shared by both clouds' coordinates, e.g. ``(0, 0, 0)``
            when each scan is in its own sensor's frame. Graphite's patch frames (the extractor's
            ``viewpoint``, which this overrides) and FPFH's normals then face it. Default None:
            a cloud that carries its sensor position (a PCD file's ``VIEWPOINT``) is described
            with it when the model expects one; FPFH's normals are oriented only by a position
            given here.
        source_viewpoint, target_viewpoint: one sensor position per cloud, in that cloud's
            coordinates (override ``viewpoint`` for that cloud).

    Returns:
        ``open3d.pipelines.registration.RegistrationResult``; ``fitness`` is the share of
        downsampled source points with a target point within the ICP distance. A failed
        registration returns (near) the identity with fitness near 0 and a GraphiteWarning,
        never an exception: judge the result with :func:`~graphite_features.assess_registration`
        (``success`` is False there), or check ``result.fitness``.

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
    if features == "fpfh" and (min_score is not None or anchor != "seeds"):
        raise InvalidArgumentError("min_score and anchor='keypoints' apply to Graphite only: FPFH has no score and no keypoints")
    device = "cpu" if device is None else device
    if features == "graphite" and extractor is None:
        resolve_device(device)  # a bad device fails here, before any work
    viewpoint = None if viewpoint is None else check_viewpoint(viewpoint)
    sensors = [check_viewpoint(v, name) if v is not None else viewpoint
               for v, name in ((source_viewpoint, "source_viewpoint"), (target_viewpoint, "target_viewpoint"))]
    src = as_point_set(source, name="source", min_points=MIN_CLOUD_POINTS)
    tgt = as_point_set(target, name="target", min_points=MIN_CLOUD_POINTS)
    voxel = _estimate_voxel(src.points) if voxel_size is None else check_positive("voxel_size", voxel_size)
    _check_voxel_units(voxel, voxel_size is not None, {"source": src.points, "target": tgt.points} if voxel_size is not None
                       else {"target": tgt.points})
    dist = cfg.ransac_distance_factor * voxel if max_correspondence_distance is None else check_positive(
        "max_correspondence_distance", max_correspondence_distance)
    if num_threads is None and extractor is not None:
        num_threads = extractor.num_threads
    threads = resolve_num_threads(num_threads)
    with limit_threads(threads, open3d=True):
        src_d, tgt_d = downsample_with_normals(src, voxel, cfg), downsample_with_normals(tgt, voxel, cfg)
        if features == "fpfh":
            src_d, tgt_d = (d if v is None else PointSet(d.points, orient_normals(d.points, d.normals, v), d.viewpoint)
                            for d, v in zip((src_d, tgt_d), sensors))
        for name, d, full in (("source", src_d, src), ("target", tgt_d, tgt)):
            if len(d) < MIN_CLOUD_POINTS:
                raise InvalidArgumentError(
                    f"voxel_size={voxel:g} leaves only {len(d)} of the {name}'s {len(full)} points ({MIN_CLOUD_POINTS} needed); "
                    + ("use a smaller voxel_size" if voxel_size is not None else
                       "it was estimated from the source: are both clouds in the same units? Else pass a smaller voxel_size"))
        seed_count, seed_method = cfg.num_seeds, "fps"
        if features == "graphite":
            if extractor is None:
                radius = "model" if cfg.patch_radius_factor is None else cfg.patch_radius_factor * voxel
                extractor = GraphiteExtractor(weights, patch_radius=radius, voxel_size=voxel,
                                              num_seeds=cfg.graphite_num_seeds, num_threads=threads, device=device)
            elif extractor.num_threads != threads:  # its calls run on the thread count decided here
                extractor = extractor.replace(num_threads=threads)
            seed_count, seed_method = extractor.num_seeds, extractor.seed_method
            seed = extractor.seed if seed is None else seed
        seed = 0 if seed is None else int(seed)
        if num_seeds is not None:
            seed_count = check_positive_int("num_seeds", num_seeds)

        seeds_s = select_seeds(src_d.points, None, default_count=seed_count, method=seed_method, rng_seed=seed)
        seeds_t = select_seeds(tgt_d.points, None, default_count=seed_count, method=seed_method, rng_seed=seed + 1)
        common = dict(features=features, extractor=extractor, voxel=voxel, config=cfg, min_score=min_score, anchor=anchor)
        report = progress or (lambda stage, done, total: None)
        desc_s, kp_s = describe_for_matching(src_d, seeds_s, **common, viewpoint=sensors[0],
                                             progress=lambda done, total: report("describing source", done, total))
        desc_t, kp_t = describe_for_matching(tgt_d, seeds_t, **common, viewpoint=sensors[1],
                                             progress=lambda done, total: report("describing target", done, total))
        if len(desc_s) < 3 or len(desc_t) < 3:
            return _failed_result(f"registration failed: {len(desc_s)} source and {len(desc_t)} target patches have a score "
                                  f"above min_score={min_score} (3 needed in each); lower min_score")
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
        report("RANSAC", 0, 1)
        with reproducible_open3d(seed):
            result = reg.registration_ransac_based_on_correspondence(
                src_pcd, tgt_pcd, o3d.utility.Vector2iVector(corres), dist,
                reg.TransformationEstimationPointToPoint(False), 3, checkers,
                reg.RANSACConvergenceCriteria(cfg.max_iteration, cfg.confidence))
        report("RANSAC", 1, 1)
        if icp:
            report("ICP", 0, 1)
            with reproducible_open3d(seed):
                result = reg.registration_icp(
                    src_pcd, tgt_pcd, cfg.icp_distance_factor * voxel, result.transformation,
                    reg.TransformationEstimationPointToPlane(), reg.ICPConvergenceCriteria(max_iteration=50))
            report("ICP", 1, 1)
        if is_unregistered(result.transformation, result.fitness, voxel):
            warnings.warn(f"registration failed: fitness {result.fitness:.4f} with a near-identity motion at voxel_size={voxel:g}; "
                          "check that the clouds overlap and are in the units of voxel_size", GraphiteWarning, stacklevel=2)
        return result
