"""The options of the two public jobs, as frozen dataclasses: change them with :func:`dataclasses.replace`.

:class:`ExtractorOptions` says how a :class:`~graphite_features.GraphiteExtractor` cuts and
describes patches; :class:`RegistrationConfig` holds :func:`~graphite_features.register`'s factors
and counts. In both, None means "the default": the model's own setting (read from its weights
file) or one chosen for the cloud or the machine.
"""

from __future__ import annotations

import dataclasses
import numbers
from dataclasses import dataclass

import numpy as np

from .errors import InvalidArgumentError, check_positive, check_positive_int, check_radius_scales, check_viewpoint

#: ``ExtractorOptions.patch_radius`` for nearest-neighbour patches: the ``patch_size`` nearest points, no radius.
NEAREST_NEIGHBOURS = "knn"
#: Seed-selection rules: farthest-point sampling or uniform random points.
SEED_METHODS = ("fps", "random")
#: Patches per forward pass on the CPU when ``ExtractorOptions.batch_size`` is None: a batch's layer
#: activations then stay in the processor's cache, where the network runs faster per patch than at 512.
CPU_BATCH_SIZE = 128
#: Patches per forward pass on a GPU when ``ExtractorOptions.batch_size`` is None.
GPU_BATCH_SIZE = 512


@dataclass(frozen=True)
class ExtractorOptions:
    """How a :class:`~graphite_features.GraphiteExtractor` cuts and describes patches.

    Give them as keywords (``GraphiteExtractor(voxel_size=0.025)``) or as an instance
    (``GraphiteExtractor(options=ExtractorOptions(...))``); ``extractor.replace(**changes)`` makes
    a copy with some changed. Every value is checked here, with an error naming the option.

    Attributes:
        patch_radius: patch radius R in the cloud's units. None (default): the model's own radius
            at the cloud's scale: its radius in voxels times ``voxel_size`` when that is given,
            else its radius in point spacings times the cloud's point spacing, so a cloud in
            millimetres is described as the same cloud in metres. A number fixes it.
            ``"knn"`` (:data:`NEAREST_NEIGHBOURS`): every patch is the ``patch_size`` nearest
            points, scaled by the farthest of them.
        patch_size: members per patch n; None: the model's. Patches with fewer points inside the
            radius are masked, never padded with points from outside it.
        voxel_size: the voxel the cloud was downsampled with, in its units; with the default
            ``patch_radius`` the radius is then exactly the model's radius in voxels. None: the
            scale is read from the cloud's point spacing.
        radius_scales: patch radii as multiples of the patch radius, described side by side:
            ``(1.0, 0.75)`` describes every seed at R and at 0.75 R and returns the two unit
            descriptors concatenated and divided by sqrt(2) (64 numbers, unit length). Keypoints
            and scores come from the first radius. Default ``(1.0,)``: one radius, 32 numbers.
            Describing takes about as many times longer as there are radii.
        num_seeds: patches ``compute`` describes when it is given no seeds (every point of a
            smaller cloud).
        seed_method: ``"fps"`` (farthest-point sampling, default) or ``"random"``.
        seed: seeds the seed selection, so results repeat.
        viewpoint: the sensor position (x, y, z) in the cloud's coordinates, e.g. ``(0, 0, 0)`` for
            a depth or lidar scan in its sensor's frame. Each patch's frame then faces the sensor,
            which makes it repeatable on the near-planar patches that fill indoor scans. None: the
            cloud's own sensor position when it carries one (a PCD file's ``VIEWPOINT``, a
            :class:`~graphite_features.io.PointSet`'s ``viewpoint``) and the model expects one;
            otherwise each frame is signed from the patch's shape alone, as clouds with no single
            sensor (objects, merged maps) need. Move it with the cloud if you transform the cloud.
        normal_max_nn: neighbours used to estimate normals when the cloud has none.
        device: ``"cpu"`` (default), ``"cuda"``, ``"cuda:N"`` or ``"auto"``.
        batch_size: patches per forward pass; None: one that suits the device
            (:data:`CPU_BATCH_SIZE` on the CPU, where a batch then stays in the processor's cache,
            :data:`GPU_BATCH_SIZE` on a GPU). It bounds memory; descriptors depend on it only by float rounding (under 1e-7).
        num_threads: CPU threads for a call (torch, Open3D and the KD-tree); None: the cores not
            kept busy by other processes when the call starts, at most ``torch.get_num_threads()``.
            The caller's torch and Open3D settings are restored afterwards. On the CPU with two
            threads or more, that many batches of patches are described at once, each on one torch
            thread, so the descriptors are those of ``num_threads=1`` whatever the count. A call
            made inside another thread limit (:func:`graphite_features.threads.limit_threads`, as
            ``register`` uses) keeps that limit and describes one batch at a time.
    """

    patch_radius: float | str | None = None
    patch_size: int | None = None
    voxel_size: float | None = None
    radius_scales: tuple[float, ...] = (1.0,)
    num_seeds: int = 5000
    seed_method: str = "fps"
    seed: int = 0
    viewpoint: tuple[float, float, float] | None = None
    normal_max_nn: int = 30
    device: str = "cpu"
    batch_size: int | None = None
    num_threads: int | None = None

    def __post_init__(self) -> None:
        radius = self.patch_radius
        if isinstance(radius, str):
            if radius != NEAREST_NEIGHBOURS:
                raise InvalidArgumentError(f"patch_radius must be a number, None (the model's) or {NEAREST_NEIGHBOURS!r} "
                                           f"(nearest-neighbour patches), got {radius!r}")
        elif radius is not None:
            self._set("patch_radius", check_positive("patch_radius", radius))
        if self.patch_size is not None:
            self._set("patch_size", check_positive_int("patch_size", self.patch_size, minimum=2))
        if self.voxel_size is not None:
            self._set("voxel_size", check_positive("voxel_size", self.voxel_size))
        self._set("radius_scales", check_radius_scales("radius_scales", self.radius_scales))
        if radius == NEAREST_NEIGHBOURS and self.radius_scales != (1.0,):
            raise InvalidArgumentError(f"radius_scales needs a patch radius: nearest-neighbour patches "
                                       f"(patch_radius={NEAREST_NEIGHBOURS!r}) have none")
        self._set("num_seeds", check_positive_int("num_seeds", self.num_seeds))
        if self.seed_method not in SEED_METHODS:
            raise InvalidArgumentError(f"seed_method must be one of {SEED_METHODS}, got {self.seed_method!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, numbers.Integral):
            raise InvalidArgumentError(f"seed must be an integer, got {self.seed!r}")
        self._set("seed", int(self.seed))
        if self.viewpoint is not None:
            self._set("viewpoint", tuple(float(v) for v in check_viewpoint(self.viewpoint)))
        self._set("normal_max_nn", check_positive_int("normal_max_nn", self.normal_max_nn, minimum=3))
        if not isinstance(self.device, str):
            self._set("device", str(self.device))
        if self.batch_size is not None:
            self._set("batch_size", check_positive_int("batch_size", self.batch_size))
        if self.num_threads is not None:
            self._set("num_threads", check_positive_int("num_threads", self.num_threads))

    def _set(self, name: str, value) -> None:
        object.__setattr__(self, name, value)

    @property
    def sensor(self) -> np.ndarray | None:
        """``viewpoint`` as a (3,) float64 array, or None."""
        return None if self.viewpoint is None else np.array(self.viewpoint, dtype=np.float64)

    def with_changes(self, **changes) -> ExtractorOptions:
        """A copy with ``changes`` applied (:func:`dataclasses.replace`), refusing unknown names."""
        unknown = set(changes) - {f.name for f in dataclasses.fields(self)}
        if unknown:
            raise InvalidArgumentError(f"unknown extractor options {sorted(unknown)}; known: "
                                       f"{[f.name for f in dataclasses.fields(self)]}")
        return dataclasses.replace(self, **changes) if changes else self


#: ``RegistrationConfig.estimator`` values: RANSAC then candidate matches and consensus where its support is weak
#: (the default), or Open3D's RANSAC alone.
ESTIMATORS = ("consensus", "ransac")
#: ``RegistrationConfig.ransac_evaluation_points`` for scoring RANSAC hypotheses on every source point, as Open3D does.
EVERY_POINT = "all"


@dataclass(frozen=True)
class RegistrationConfig:
    """The factors and counts of :func:`~graphite_features.register`; distances are multiples of the voxel size.

    Attributes:
        normal_radius_factor, normal_max_nn: normal estimation within this many voxels, at most
            this many neighbours (Open3D's tutorial: 2, 30).
        patch_radius_factor: Graphite patch radius in voxels; None: the model's own
            (``ModelSettings.patch_radius_voxels`` of its weights file).
        fpfh_radius_factor, fpfh_max_nn: FPFH's search radius in voxels and neighbour cap
            (Open3D's tutorial: 5, 100).
        num_seeds: points described per cloud with FPFH (the 3DMatch convention: 5000).
        graphite_num_seeds: farthest-point patches described per cloud with Graphite.
        graphite_radius_scales: patch radii of the Graphite extractor, as multiples of its patch
            radius, described side by side (:attr:`ExtractorOptions.radius_scales`); None: the
            model's own (``ModelSettings.register_radius_scales``). ``(1.0,)``: one radius, faster.
        consistency_filter: before RANSAC, keep only the correspondences that the best-supported
            pose of the spatial-consistency filter explains
            (:func:`~graphite_features.pipeline.filter_consistent`, second-order spatial
            compatibility after SC2-PCR). False: RANSAC sees every match.
        consistency_distance_factor: that filter's compatibility and inlier distance in voxels
            (4: 0.1 m at 3DMatch's 2.5 cm, the benchmark's inlier distance).
        ransac_distance_factor: RANSAC's inlier distance in voxels (Open3D's tutorial: 1.5).
        icp_distance_factor: ICP's correspondence distance in voxels.
        icp_points: ``"all"`` (:data:`EVERY_POINT`): ICP iterates on every source point. A count: on at
            most that many drawn at random (seeded), its pose scored on the whole source
            (:func:`~graphite_features.pipeline.refine_icp`): 3000 takes about a third of the time on
            a 2.5 cm scan, and on the 3DMatch validation pairs left one pair a list further than
            the success thresholds (0.36 and 0.42 m against 0.28 and 0.19 m).
        max_iteration, confidence: RANSAC's stopping criteria (Open3D's defaults: 100000, 0.999).
        ransac_evaluation_points: Open3D's RANSAC scores every hypothesis on every source point,
            most of its time on a scan. A count scores hypotheses on the correspondences' source
            points plus that many others drawn at random (seeded); the pose returned is scored on
            the whole cloud (:func:`~graphite_features.pipeline.solve_ransac`). ``"all"``
            (:data:`EVERY_POINT`): every point, as Open3D does.
        edge_length_similarity: ``CorrespondenceCheckerBasedOnEdgeLength``'s threshold.
        estimator: how the pose comes from the matches. ``"consensus"`` (default): the consistency
            filter (when on) and Open3D's RANSAC on the mutual matches; where that pose brings fewer
            than ``weak_support`` of the mutual matches within ``consistency_distance_factor``
            voxels (:func:`~graphite_features.pipeline.match_support`), ``match_candidates``
            candidates per patch in both directions
            (:func:`~graphite_features.pipeline.candidate_correspondences`) and the pose with most
            inliers among them (:func:`~graphite_features.pipeline.solve_consensus`, the RANSAC pose
            competing; with both sensor positions known, poses that put the scans in each other's
            seen free space are passed over); then ICP. Pairs with strong support cost what
            ``"ransac"`` costs. ``"ransac"``: the filter and RANSAC alone, then ICP.
        match_candidates: candidates per patch and direction of the ``"consensus"`` estimator's second stage.
        weak_support: mutual matches within the consistency distance below which the
            ``"consensus"`` estimator's second stage runs.
        dense_pass: with ``"consensus"``: the second stage describes each cloud again at the patches
            a pick of twice as many adds (``graphite_num_seeds`` or ``num_seeds``), and matches all of
            them; about doubles the time of the pairs it runs on.
        cascade: Graphite only: describe ``cascade_num_seeds`` of the patches at the first radius
            first, fit the consistency filter's pose to their mutual matches and, when at least
            ``cascade_support`` matches support it (and, with both sensor positions known, it keeps
            to the free space the sensors saw), refine it with ICP and stop there
            (:mod:`graphite_features.cascade`); otherwise describe the rest (every seed at every
            radius, the first pass's descriptors reused) and run the full stages. False: always
            the full stages.
        cascade_num_seeds: patches a cloud of the first pass (farthest points among the seeds).
        cascade_support: mutual matches within ``consistency_distance_factor`` voxels that the
            first pass's pose needs to be accepted.
    """

    normal_radius_factor: float = 2.0
    normal_max_nn: int = 30
    patch_radius_factor: float | None = None
    fpfh_radius_factor: float = 5.0
    fpfh_max_nn: int = 100
    num_seeds: int = 5000
    graphite_num_seeds: int = 1500
    graphite_radius_scales: tuple[float, ...] | None = None
    consistency_filter: bool = True
    consistency_distance_factor: float = 4.0
    ransac_distance_factor: float = 1.5
    icp_distance_factor: float = 1.0
    icp_points: int | str = EVERY_POINT
    max_iteration: int = 100_000
    confidence: float = 0.999
    ransac_evaluation_points: int | str = 2000
    edge_length_similarity: float = 0.9
    estimator: str = "consensus"
    match_candidates: int = 1
    weak_support: int = 30
    dense_pass: bool = False
    cascade: bool = True
    cascade_num_seeds: int = 500
    cascade_support: int = 25

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if v is None and f.name in ("patch_radius_factor", "graphite_radius_scales"):
                continue
            if f.name in ("consistency_filter", "dense_pass", "cascade"):
                if not isinstance(v, bool):
                    raise InvalidArgumentError(f"RegistrationConfig.{f.name} must be True or False, got {v!r}")
                continue
            if f.name == "estimator":
                if v not in ESTIMATORS:
                    raise InvalidArgumentError(f"RegistrationConfig.estimator must be one of {ESTIMATORS}, got {v!r}")
                continue
            if f.name in ("ransac_evaluation_points", "icp_points"):
                if v != EVERY_POINT and (isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < 1):
                    raise InvalidArgumentError(f"RegistrationConfig.{f.name} must be an integer >= 1 or "
                                               f"{EVERY_POINT!r}, got {v!r}")
                continue
            if f.name == "graphite_radius_scales":
                if not isinstance(v, tuple):  # the config is frozen and hashable
                    raise InvalidArgumentError(f"RegistrationConfig.graphite_radius_scales must be a tuple, got {v!r}")
                check_radius_scales(f"RegistrationConfig.{f.name}", v)
                continue
            if (isinstance(v, int) and not isinstance(v, bool)) or f.name in ("match_candidates", "weak_support", "cascade_num_seeds", "cascade_support"):
                check_positive_int(f"RegistrationConfig.{f.name}", v)
            else:
                check_positive(f"RegistrationConfig.{f.name}", v)
        if not 0 < self.confidence < 1 or not 0 < self.edge_length_similarity < 1:
            raise InvalidArgumentError("RegistrationConfig.confidence and edge_length_similarity must lie in (0, 1)")
