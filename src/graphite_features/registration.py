"""``register``: prepare, describe, match, Open3D correspondence RANSAC, then point-to-plane ICP.

The stages are the public functions of :mod:`graphite_features.pipeline`; ``register`` chooses
the voxel and the features, and composes them. The same solver runs on Graphite or on Open3D
FPFH features, so the two compare on equal terms.
"""

from __future__ import annotations

import functools
import os
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np
import open3d as o3d

from .assessment import failure_message, is_unregistered
from .bundled import MODEL_NAMES, is_model_name
from .cascade import describe_rest_of, first_pass_positions, solve_first_pass
from .config import RegistrationConfig
from .errors import GraphiteWarning, InvalidArgumentError, check_positive, check_viewpoint
from .extractor import MIN_CLOUD_POINTS, GraphiteExtractor
from .io.conversion import PointSet, as_point_set, to_legacy_point_cloud
from .patches import point_spacing
from .pipeline import (
    RegistrationFailed,
    TooFewPointsError,
    candidate_correspondences,
    check_describe_options,
    describe_cloud,
    filter_consistent,
    match_correspondences,
    match_support,
    pick_seeds,
    prepare_cloud,
    refine_icp,
    solve_consensus,
    solve_ransac,
)
from .threads import limit_threads, one_thread_workers, resolve_num_threads
from .weights import file_version

reg = o3d.pipelines.registration

#: ``features=`` names other than the bundled models' (:func:`~graphite_features.list_models`).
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


def _failed_result(message: str, stacklevel: int = 3) -> reg.RegistrationResult:
    warnings.warn(message, GraphiteWarning, stacklevel=stacklevel)
    return reg.RegistrationResult()  # identity, fitness 0: the documented failure signal


def default_extractor(voxel_size: float, weights=None, *, config: RegistrationConfig | None = None,
                      device: str = "cpu", num_threads: int | None = None) -> GraphiteExtractor:
    """The extractor ``register(features="graphite")`` describes with at ``voxel_size``.

    The model's own patch radius in voxels (``config.patch_radius_factor`` voxels when set),
    ``config.graphite_num_seeds`` farthest-point patches a cloud, and the radii
    ``config.graphite_radius_scales`` side by side (default: the model's own,
    ``ModelSettings.register_radius_scales``).

    Args:
        voxel_size: the registration's voxel in the clouds' units.
        weights: a bundled model's name or a weights file (None: the default model).
        config: the factors (default ``RegistrationConfig()``). device, num_threads: as
            :class:`~graphite_features.GraphiteExtractor`.
    """
    cfg = config or RegistrationConfig()
    voxel = check_positive("voxel_size", voxel_size)
    radius = None if cfg.patch_radius_factor is None else cfg.patch_radius_factor * voxel
    ext = GraphiteExtractor(weights, patch_radius=radius, voxel_size=voxel, num_seeds=cfg.graphite_num_seeds,
                            num_threads=num_threads, device=device)
    scales = ext.settings.register_radius_scales if cfg.graphite_radius_scales is None else cfg.graphite_radius_scales
    return ext if scales == ext.options.radius_scales else ext.replace(radius_scales=scales)


def features_on_device(features, voxel_size: float, device: str = "cpu", config: RegistrationConfig | None = None):
    """``features`` for :func:`register` with its network on ``device``: a model name, a weights file
    or "graphite" becomes that model's :func:`default_extractor` on ``device``; "fpfh", an
    extractor (which has its own device) and anything on the CPU are returned as they are."""
    if device == "cpu" or features == "fpfh" or not isinstance(features, str | os.PathLike):
        return features
    return default_extractor(voxel_size, None if features == "graphite" else features, config=config, device=device)


def _describer(features, voxel: float, threads: int, cfg: RegistrationConfig) -> GraphiteExtractor | str:
    """``features`` as ``describe_cloud`` takes it: "fpfh", or the extractor to describe with."""
    if isinstance(features, GraphiteExtractor):
        return features if features.options.num_threads == threads else features.replace(num_threads=threads)
    if features == "fpfh":
        return "fpfh"
    weights = None if features == "graphite" else features
    path = None if weights is None or (is_model_name(weights) and not Path(weights).is_file()) else Path(weights)
    version = file_version(path) if path is not None and path.is_file() else None
    return _register_extractor(voxel, weights, version, cfg.patch_radius_factor, cfg.graphite_num_seeds,
                               cfg.graphite_radius_scales, threads)


@functools.lru_cache(maxsize=8)
def _register_extractor(voxel: float, weights, version, patch_radius_factor, num_seeds: int, radius_scales,
                        threads: int) -> GraphiteExtractor:
    """:func:`default_extractor` for ``register``'s own use, built once per model (and version of its file),
    voxel, describing factors and thread count: building one costs tens of milliseconds, and
    ``register`` only reads it."""
    cfg = RegistrationConfig(patch_radius_factor=patch_radius_factor, graphite_num_seeds=num_seeds,
                             graphite_radius_scales=radius_scales)
    return default_extractor(voxel, weights, config=cfg, num_threads=threads)


def check_features(features) -> None:
    """Refuse a ``features=`` value ``register`` cannot describe with (see :func:`register`)."""
    if isinstance(features, GraphiteExtractor | os.PathLike):
        return
    if not isinstance(features, str) or (is_model_name(features) and features not in FEATURE_KINDS + MODEL_NAMES):
        raise InvalidArgumentError(f"features must be 'graphite', 'fpfh', a bundled model's name {list(MODEL_NAMES)}, a weights "
                                   f"file or a GraphiteExtractor, got {features!r}")


def _viewpoints(viewpoint) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(source's, target's) sensor position from ``register``'s ``viewpoint``: None, one (3,) or a pair."""
    if viewpoint is None:
        return None, None
    if isinstance(viewpoint, (tuple, list)) and len(viewpoint) == 2:
        return tuple(None if v is None else check_viewpoint(v, f"viewpoint[{i}]") for i, v in enumerate(viewpoint))
    try:
        shape = np.shape(viewpoint)
    except ValueError:
        shape = None
    if shape == (2, 3):
        return check_viewpoint(viewpoint[0], "viewpoint[0]"), check_viewpoint(viewpoint[1], "viewpoint[1]")
    v = check_viewpoint(viewpoint)
    return v, v


_STAGE_NAMES = ("describing source", "describing target")


def _for_both(work: Callable[[int], object], features, threads: int) -> list:
    """``[work(0), work(1)]``: the source's and the target's describing.

    Graphite on the CPU with two threads or more describes the two clouds at once, each on one
    thread: much of a cloud's describing time is numpy and scipy code that runs on one core whatever
    torch's setting, so two clouds side by side use two cores better than one cloud after the
    other on two threads. The results are those of ``num_threads=1``. Otherwise (FPFH, a GPU, one
    thread, or a call made inside another thread limit, which keeps that limit: see
    :func:`~graphite_features.threads.limit_threads`) one cloud after the other on ``threads`` threads.
    """
    if threads >= 2 and isinstance(features, GraphiteExtractor) and features.device.type == "cpu":
        with one_thread_workers(2, open3d_threads=1, name="graphite-describe") as pool:
            if pool is not None:
                return list(pool.map(work, (0, 1)))
    with limit_threads(threads, open3d=True):
        return [work(0), work(1)]


def _describe_both(clouds, seeds, sensors, common: dict, report, threads: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """:func:`describe_cloud` of the source and of the target: ``[(descriptors, indices)] * 2`` (see :func:`_for_both`)."""
    def describe(i: int):
        return describe_cloud(clouds[i], seeds[i], **common, viewpoint=sensors[i],
                              progress=lambda done, total: report(_STAGE_NAMES[i], done, total))

    return _for_both(describe, common["features"], threads)


def _cascade_describe(clouds, seeds, sensors, extractor: GraphiteExtractor, voxel: float, cfg: RegistrationConfig, *,
                      solve_sensors, seed: int, report, threads: int):
    """The first pass (:mod:`~graphite_features.cascade`), then, unless its pose is accepted, the rest of the patches.

    Returns ``(first, described)``: the :class:`~graphite_features.cascade.FirstPass`, and when it
    was not accepted ``[(descriptors, indices)] * 2`` of every seed at every radius, as
    :func:`describe_cloud` describes them (the first pass's descriptors reused), else None.
    """
    one = extractor.replace(radius_scales=extractor.options.radius_scales[:1])
    first = [first_pass_positions(c.points, s, cfg.cascade_num_seeds) for c, s in zip(clouds, seeds)]

    def describe_first(i: int) -> np.ndarray:
        return one.describe(clouds[i], seeds[i][first[i]], keypoints=False, viewpoint=sensors[i],
                            progress=lambda done, total: report(_STAGE_NAMES[i], done, total)).descriptors

    quick = _for_both(describe_first, extractor, threads)
    report("first pass", 0, 1)
    with limit_threads(threads, open3d=True):
        found = solve_first_pass(clouds[0], clouds[1], (quick[0], seeds[0][first[0]]), (quick[1], seeds[1][first[1]]), voxel, cfg,
                           sensors=solve_sensors, seed=seed)
    report("first pass", 1, 1)
    if found.accepted:
        return found, None

    def describe_rest(i: int) -> tuple[np.ndarray, np.ndarray]:
        return describe_rest_of(extractor, clouds[i], seeds[i], first[i], quick[i], viewpoint=sensors[i],
                                progress=lambda done, total: report(_STAGE_NAMES[i], done, total)), np.asarray(seeds[i])

    return found, _for_both(describe_rest, extractor, threads)


def register(
    source,
    target,
    voxel_size: float | None = None,
    *,
    features="graphite",
    icp: bool = True,
    seed: int = 0,
    mutual_filter: bool = True,
    min_score: float | None = None,
    anchor: str = "seeds",
    viewpoint=None,
    config: RegistrationConfig | None = None,
    num_threads: int | None = None,
    progress: Progress | None = None,
) -> reg.RegistrationResult:
    """Register ``source`` onto ``target``: the returned transformation maps source into target.

    Pipeline (the stages of :mod:`graphite_features.pipeline`): voxel-downsample both clouds
    and give them normals (:func:`~graphite_features.pipeline.prepare_cloud`), pick
    farthest-point seeds, describe them with Graphite or FPFH (``describe_cloud``), match
    descriptors (mutual nearest neighbours, ``match_correspondences``), keep the spatially consistent
    matches (``filter_consistent``, unless ``config.consistency_filter`` is off), Open3D
    ``registration_ransac_based_on_correspondence`` with edge-length and distance checkers
    (``solve_ransac``); where that pose has few inliers among the matches (``match_support``),
    several candidate matches per patch (``candidate_correspondences``) and the pose with most
    inliers among them (``solve_consensus``; ``config.estimator="ransac"`` skips this); then
    point-to-plane ICP on the downsampled clouds (``refine_icp``). Graphite and FPFH go through
    the same stages.

    Args:
        source, target: any supported clouds (not modified).
        voxel_size: downsampling voxel in the clouds' units; None estimates it with
            :func:`estimate_voxel_size` from the source. RANSAC and ICP distances (and the
            default extractor's patch radius) are multiples of it (see
            :class:`~graphite_features.config.RegistrationConfig`). One more than 10x below a
            cloud's point spacing is refused as a unit mistake (mm vs m); one more than 10x above
            a cloud's estimated voxel size draws a GraphiteWarning.
        features: what describes the seeds:

            * ``"graphite"`` (default): the default model (:data:`~graphite_features.bundled.DEFAULT_MODEL`)
              with its own patch radius in voxels of ``voxel_size``
              (:class:`~graphite_features.weights.ModelSettings`; ``config.patch_radius_factor``
              overrides it), ``config.graphite_num_seeds`` patches a cloud, on the CPU;
            * a bundled model's name (``"graphite-objects"``, see :func:`~graphite_features.list_models`)
              or a weights file: the same with that model (:func:`default_extractor`);
            * a :class:`~graphite_features.GraphiteExtractor`, used as configured (its weights,
              patch radius, patch size, ``num_seeds``, ``seed_method``, device): the way to
              describe with a weights file, on a GPU or with another number of patches;
            * ``"fpfh"``: Open3D FPFH at ``config.fpfh_radius_factor`` voxels on
              ``config.num_seeds`` points a cloud.
        icp: refine with point-to-plane ICP.
        seed: seeds the seed selection and RANSAC. Results repeat for a given seed: RANSAC runs
            single-threaded with Open3D's RNG seeded (see :func:`~graphite_features.pipeline.reproducible_open3d`).
        mutual_filter: keep only mutual nearest-neighbour matches (default). With fewer than 3 of
            them, ``register`` falls back to the one-way matches and says so with a GraphiteWarning.
            False: every source patch's nearest match.
        min_score: keep only Graphite patches whose score exceeds it (the paper uses 0.2). The
            scores do not predict which patches match (patches picked by score register fewer
            pairs than farthest-point ones, see :class:`~graphite_features.GraphiteFeatures`):
            leave it None unless measured on your data. Refused with ``features="fpfh"`` (FPFH
            has no score).
        anchor: where a Graphite correspondence is placed: "seeds" (the patch centre the
            descriptor describes; default, the more accurate on our benchmarks) or "keypoints"
            (the node with the largest keypoint value in the patch; refused with ``features="fpfh"``).
        viewpoint: the sensor position, in each cloud's own coordinates: one ``(x, y, z)`` for
            both clouds (e.g. ``(0, 0, 0)`` when each scan is in its own sensor's frame) or a
            pair ``(source's, target's)`` (either may be None). Graphite's patch frames (the
            extractor's ``viewpoint``, which this overrides) and FPFH's normals then face it.
            None (default): a cloud that carries its sensor position (a PCD file's
            ``VIEWPOINT``) is described with it when the model expects one; FPFH's normals are
            oriented only by a position given here. The consensus stage's free-space check uses
            the two positions too (given or carried; without both it is skipped).
        config: the pipeline's factors and counts (:class:`~graphite_features.config.RegistrationConfig`).
        num_threads: CPU threads for torch and Open3D during the call; None (default) takes the
            extractor's ``num_threads`` if ``features`` is one that has it, else the cores not
            kept busy by other processes when the call starts (at most ``torch.get_num_threads()``).
            The caller's torch and Open3D settings are restored afterwards; the result changes
            with it only by float rounding. With two threads or more, Graphite on the CPU
            describes the source and the target at once, one thread each (the result is then
            the one-thread result).
        progress: optional ``progress(stage, done, total)``, called as each stage advances:
            "describing source" and "describing target" (patches), "first pass" (the cascade's pose
            and its check, 0/1 and 1/1), "RANSAC", "consensus" (on the pairs they run on) and
            "ICP" (0/1, 1/1).
            The two describing stages may report from two threads at once.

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
    check_features(features)
    if not isinstance(mutual_filter, (bool, np.bool_)):
        raise InvalidArgumentError(f"mutual_filter must be True or False, got {mutual_filter!r}")
    check_describe_options(features, min_score, anchor)
    sensors = _viewpoints(viewpoint)
    src = as_point_set(source, name="source", min_points=MIN_CLOUD_POINTS)
    tgt = as_point_set(target, name="target", min_points=MIN_CLOUD_POINTS)
    voxel = _estimate_voxel(src.points) if voxel_size is None else check_positive("voxel_size", voxel_size)
    _check_voxel_units(voxel, voxel_size is not None, {"source": src.points, "target": tgt.points} if voxel_size is not None
                       else {"target": tgt.points})
    if num_threads is None and isinstance(features, GraphiteExtractor):
        num_threads = features.options.num_threads
    threads = resolve_num_threads(num_threads)
    with limit_threads(threads, open3d=True):
        try:
            src_d, tgt_d = prepare_cloud(src, voxel, config=cfg, name="source"), prepare_cloud(tgt, voxel, config=cfg, name="target")
        except TooFewPointsError as exc:
            if voxel_size is None:  # the estimate came from the source: a target in other units lands here
                raise TooFewPointsError(voxel, exc.kept, exc.total, exc.name, "it was estimated from the source: are both "
                                        "clouds in the same units? Else pass a smaller voxel_size") from None
            raise
        describer = _describer(features, voxel, threads, cfg)
        seed = int(seed)
        seeds_s = pick_seeds(src_d, describer, config=cfg, seed=seed)
        seeds_t = pick_seeds(tgt_d, describer, config=cfg, seed=seed + 1)
    common = dict(features=describer, voxel_size=voxel, config=cfg, min_score=min_score, anchor=anchor)
    report = progress or (lambda stage, done, total: None)
    solve_sensors = _sensors((src_d, tgt_d), sensors)
    if _cascades(describer, cfg, min_score, anchor, (seeds_s, seeds_t)):
        found, described = _cascade_describe((src_d, tgt_d), (seeds_s, seeds_t), sensors, describer, voxel, cfg,
                                             solve_sensors=solve_sensors, seed=seed, report=report, threads=threads)
        if described is None:
            with limit_threads(threads, open3d=True):
                return _refine(src_d, tgt_d, found.transformation, voxel, cfg, seed=seed, icp=icp, report=report)
    else:
        described = _describe_both((src_d, tgt_d), (seeds_s, seeds_t), sensors, common, report, threads)
    (desc_s, kp_s), (desc_t, kp_t) = described
    if min_score is not None and (len(desc_s) < 3 or len(desc_t) < 3):
        return _failed_result(f"registration failed: {len(desc_s)} source and {len(desc_t)} target patches have a score "
                              f"above min_score={min_score} (3 needed in each); lower min_score")

    def more():
        with limit_threads(threads, open3d=True):
            extra = [np.setdiff1d(pick_seeds(cloud, describer, config=cfg, seed=seed + k, scale=2), first)
                     for k, (cloud, first) in enumerate(((src_d, seeds_s), (tgt_d, seeds_t)))]
        return _describe_both((src_d, tgt_d), extra, sensors, common, report, threads)

    with limit_threads(threads, open3d=True):
        return _solve((src_d, tgt_d), ((desc_s, kp_s), (desc_t, kp_t)), voxel, cfg, seed=seed, icp=icp, mutual=mutual_filter,
                      sensors=solve_sensors, more=more, report=report)


def _cascades(describer, cfg: RegistrationConfig, min_score, anchor: str, seeds) -> bool:
    """Whether ``register`` runs the cascade's first pass: Graphite patches anchored at their seeds,
    no score filter, and more seeds in each cloud than the first pass describes."""
    return (cfg.cascade and isinstance(describer, GraphiteExtractor) and min_score is None and anchor == "seeds"
            and min(len(s) for s in seeds) > cfg.cascade_num_seeds)


def _refine(src_d: PointSet, tgt_d: PointSet, pose: np.ndarray, voxel: float, cfg: RegistrationConfig, *, seed: int,
            icp: bool, report) -> reg.RegistrationResult:
    """The accepted first-pass pose, refined by ICP (or scored as it is without ICP)."""
    return _icp(src_d, tgt_d, pose, voxel, cfg, seed=seed, report=report) if icp else _scored(src_d, tgt_d, pose, voxel, cfg)


def _icp(src_d: PointSet, tgt_d: PointSet, pose: np.ndarray, voxel: float, cfg: RegistrationConfig, *, seed: int,
         report) -> reg.RegistrationResult:
    """``register``'s ICP from ``pose``, reported as the "ICP" stage."""
    report("ICP", 0, 1)
    result = refine_icp(src_d, tgt_d, pose, cfg.icp_distance_factor * voxel, seed=seed, max_points=cfg.icp_points)
    report("ICP", 1, 1)
    return result


def _scored(src_d: PointSet, tgt_d: PointSet, pose: np.ndarray, voxel: float, cfg: RegistrationConfig) -> reg.RegistrationResult:
    """``pose`` scored as it is, at RANSAC's inlier distance (what a pose without ICP is returned as)."""
    return reg.evaluate_registration(to_legacy_point_cloud(src_d.points), to_legacy_point_cloud(tgt_d.points),
                                     cfg.ransac_distance_factor * voxel, pose)


def register_described(source, target, source_features, target_features, voxel_size: float, *, first_pass=None, more=None,
                       icp: bool = True, seed: int = 0, mutual_filter: bool = True, viewpoint=None,
                       config: RegistrationConfig | None = None, num_threads: int | None = None,
                       progress: Progress | None = None) -> reg.RegistrationResult:
    """:func:`register`'s stages after describing: the cascade's first pass, matches, the estimator, ICP.

    For clouds already prepared and described with the stages of :mod:`graphite_features.pipeline`
    (``prepare_cloud``, ``pick_seeds``, ``describe_cloud``) as ``register`` prepares and describes
    them, this returns ``register``'s result exactly: a benchmark or a custom describer calls it to
    run the estimator on descriptors it keeps.

    Args:
        source, target: PointSets from :func:`~graphite_features.pipeline.prepare_cloud`.
        source_features, target_features: ``(descriptors (S, D), point indices (S,))`` of each cloud,
            as :func:`~graphite_features.pipeline.describe_cloud` returns them.
        voxel_size: the voxel they were prepared with, in their units.
        first_pass: with ``config.cascade``: ``(source's, target's)`` ``(descriptors (C, D), point
            indices (C,))`` of the cascade's first pass, as ``register`` describes it (the seeds at
            :func:`~graphite_features.cascade.first_pass_positions`, the extractor's first radius
            alone); its pose is tried first and, when accepted, refined and returned without the
            other stages. None: no first pass (``register`` runs none for FPFH, a score filter,
            keypoint anchors, or clouds with no more seeds than ``config.cascade_num_seeds``).
        more: with ``config.dense_pass``: a callable returning the second pass's
            ``((descriptors, indices), (descriptors, indices))`` of the source and the target (the
            patches a pick of twice as many adds, as ``register`` describes them); None: no second pass.
        icp, seed, mutual_filter, viewpoint, config, num_threads, progress: as :func:`register`
            (``viewpoint`` places the sensors for the consensus estimator's free-space check only;
            None: each cloud's own ``viewpoint``, if it carries one).

    Returns:
        As :func:`register`.

    Raises:
        InvalidArgumentError: clouds that are not prepared PointSets, or features whose shapes do not fit.
    """
    cfg = config or RegistrationConfig()
    voxel = check_positive("voxel_size", voxel_size)
    for name, cloud in (("source", source), ("target", target)):
        if not isinstance(cloud, PointSet) or cloud.normals is None:
            raise InvalidArgumentError(f"{name} must be a PointSet from prepare_cloud (points and normals), got {type(cloud).__name__}")
    described = [_checked_features(f"{name}_features", cloud, features)
                 for name, cloud, features in (("source", source, source_features), ("target", target, target_features))]
    report = progress or (lambda stage, done, total: None)
    sensors = _sensors((source, target), _viewpoints(viewpoint))
    with limit_threads(resolve_num_threads(num_threads), open3d=True):
        if first_pass is not None and cfg.cascade:
            quick = [_checked_features(name, cloud, features) for name, cloud, features in
                     (("first_pass[0]", source, first_pass[0]), ("first_pass[1]", target, first_pass[1]))]
            found = solve_first_pass(source, target, quick[0], quick[1], voxel, cfg, sensors=sensors, seed=int(seed))
            if found.accepted:
                return _refine(source, target, found.transformation, voxel, cfg, seed=int(seed), icp=icp, report=report)
        return _solve((source, target), described, voxel, cfg, seed=int(seed), icp=icp, mutual=bool(mutual_filter),
                      sensors=sensors, more=more, report=report)


def _checked_features(name: str, cloud: PointSet, features) -> tuple[np.ndarray, np.ndarray]:
    """``features`` as ``(descriptors (S, D), indices (S,))`` into ``cloud``, else InvalidArgumentError naming ``name``."""
    try:
        desc, idx = (np.asarray(a) for a in features)
    except (TypeError, ValueError):
        raise InvalidArgumentError(f"{name} must be (descriptors, indices), got {type(features).__name__}") from None
    if desc.ndim != 2 or idx.shape != (len(desc),) or not np.issubdtype(idx.dtype, np.integer) or (
            len(idx) and (idx.min() < 0 or idx.max() >= len(cloud.points))):
        raise InvalidArgumentError(f"{name} must be descriptors (S, D) and S point indices into the cloud, got "
                                   f"shapes {desc.shape} and {idx.shape}")
    return desc, idx


def _sensors(clouds, given) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Each cloud's sensor position: the one given, else the one it carries, else None."""
    return tuple(g if g is not None else (None if c.viewpoint is None else np.asarray(c.viewpoint, dtype=np.float64))
                 for c, g in zip(clouds, given))


def _solve(clouds, described, voxel: float, cfg: RegistrationConfig, *, seed: int, icp: bool, mutual: bool, sensors,
           more, report) -> reg.RegistrationResult:
    """Match, estimate (RANSAC; with the consensus estimator, candidates and consensus where RANSAC's support is weak), ICP."""
    src_d, tgt_d = clouds
    (desc_s, kp_s), (desc_t, kp_t) = described
    try:
        matches = match_correspondences(desc_s, kp_s, desc_t, kp_t, mutual=mutual)
    except RegistrationFailed as exc:
        return _failed_result(f"registration failed: {exc}", stacklevel=4)
    corres = matches
    if cfg.consistency_filter:
        corres = filter_consistent(src_d, tgt_d, matches, cfg.consistency_distance_factor * voxel, seed=seed)
    report("RANSAC", 0, 1)
    result = solve_ransac(src_d, tgt_d, corres, cfg.ransac_distance_factor * voxel, config=cfg, seed=seed)
    report("RANSAC", 1, 1)
    distance = cfg.consistency_distance_factor * voxel
    if cfg.estimator == "consensus" and match_support(src_d, tgt_d, matches, result.transformation, distance) < cfg.weak_support:
        report("consensus", 0, 1)
        if cfg.dense_pass and more is not None:
            (more_s, more_kp_s), (more_t, more_kp_t) = more()
            desc_s, kp_s = np.concatenate([desc_s, more_s]), np.concatenate([kp_s, more_kp_s])
            desc_t, kp_t = np.concatenate([desc_t, more_t]), np.concatenate([kp_t, more_kp_t])
        candidates = candidate_correspondences(desc_s, kp_s, desc_t, kp_t, k=cfg.match_candidates)
        found = solve_consensus(src_d, tgt_d, candidates, distance, viewpoints=sensors,
                                priors=np.asarray(result.transformation)[None])
        report("consensus", 1, 1)
        if not icp:  # ICP starts from the pose alone; without it the pose is scored here
            result = _scored(src_d, tgt_d, found.transformation, voxel, cfg)
        pose = found.transformation
    else:
        pose = result.transformation
    if icp:
        result = _icp(src_d, tgt_d, pose, voxel, cfg, seed=seed, report=report)
    if is_unregistered(result.transformation, result.fitness, voxel):
        warnings.warn(failure_message(result.fitness, voxel), GraphiteWarning, stacklevel=3)
    return result
