"""GraphiteExtractor: from a point cloud to keypoints, 32-number descriptors and the score head's scores."""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import os
import warnings
from concurrent.futures import Executor
from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch.profiler import record_function

from .config import CPU_BATCH_SIZE, GPU_BATCH_SIZE, NEAREST_NEIGHBOURS, ExtractorOptions
from .device import resolve_device
from .errors import GraphiteWarning, InvalidArgumentError, InvalidPointCloudError, check_viewpoint, warn
from .io.conversion import PointSet, as_point_set, estimate_normals
from .neighbours import PointIndex
from .network import GraphiteNet
from .patches import Patches, canonical_node_features, gather_patches_at_radii, point_spacing, select_seeds
from .threads import limit_threads, one_thread_workers, resolve_num_threads
from .weights import LEGACY_SETTINGS, ModelSettings, load_weights, settings_from_metadata

#: Fewest points a cloud may have: fewer cannot form a patch graph worth describing.
MIN_CLOUD_POINTS = 16
#: A patch radius above this many cloud diagonals is taken as a unit mistake and refused.
MAX_RADIUS_TO_EXTENT = 10.0
#: Seeds whose neighbourhoods are gathered per KD-tree query (bounds memory on huge clouds).
_GATHER_CHUNK = 8192
#: With a batch pool, a chunk of at least this many seeds per worker is gathered in parts side by
#: side: much of the gathering (the tie-stable sort, the cuts) is numpy on one core.
_PARALLEL_GATHER_MIN = 512
#: Warn when most patches are cut at ``patch_size`` points inside this share of the patch radius.
_CROWDED_REACH = 0.5
#: Models whose missing-sensor warning was given in this process (it is given once per model).
_warned_no_viewpoint: set[str] = set()


@dataclass(frozen=True)
class GraphiteFeatures:
    """Result of :meth:`GraphiteExtractor.compute`; unpacks as ``keypoints, descriptors, scores``.

    Attributes:
        keypoints: (S, 3) float64 keypoint of every patch, in the caller's frame and units.
        descriptors: (S, 32) float32 unit-norm descriptors ((S, 32 k) with k ``radius_scales``).
        scores: (S,) float32 in [0, 1], the score head's output, trained to be near 0 on flat
            patches and high on corners. It says how curved a patch is, not whether it will
            match: on the validation scans the top patches by score register fewer pairs than as
            many random or farthest-point patches at every count below 2500. Do not use the
            scores to pick patches (nor ``register``'s ``min_score``); farthest-point sampling,
            the default, picks better.
        seeds: (S,) int64 seed index of every patch into the input cloud.
        keypoint_indices: (S,) int64 index of every keypoint into the input cloud.

    ``keypoints``, ``scores`` and ``keypoint_indices`` are None when the patches were described
    with ``keypoints=False`` (descriptors only).
    """

    keypoints: np.ndarray
    descriptors: np.ndarray
    scores: np.ndarray
    seeds: np.ndarray
    keypoint_indices: np.ndarray

    def __iter__(self):
        return iter((self.keypoints, self.descriptors, self.scores))

    def __getitem__(self, i):
        """``result[0]``, ``result[1]``, ``result[2]`` (or a slice): keypoints, descriptors, scores, as the unpacking gives them."""
        return (self.keypoints, self.descriptors, self.scores)[i]

    def __len__(self) -> int:
        return len(self.seeds)


def check_prepared(ps: PointSet, seed_idx: np.ndarray) -> None:
    """Refuse what :meth:`GraphiteExtractor.describe` cannot describe, with a message naming the problem."""
    if not isinstance(ps, PointSet):
        raise InvalidArgumentError(f"describe() takes a PointSet from prepare(), got {type(ps).__name__}")
    points, normals = ps.points, ps.normals
    if not (isinstance(points, np.ndarray) and points.dtype == np.float64 and points.ndim == 2 and points.shape[1] == 3):
        raise InvalidArgumentError("describe() needs ps.points as an (N, 3) float64 array: pass the cloud through prepare() first")
    if normals is None:
        raise InvalidArgumentError("describe() needs normals (ps.normals is None): pass the cloud through prepare(), which estimates them")
    if not (isinstance(normals, np.ndarray) and normals.shape == points.shape):
        raise InvalidArgumentError(f"describe() needs ps.normals of shape {points.shape}, got {np.shape(normals)}")
    if not np.allclose(np.einsum("ij,ij->i", normals, normals), 1.0, atol=1e-4):
        raise InvalidArgumentError("describe() needs unit-length normals: pass the cloud through prepare(), which normalises them")
    idx = np.asarray(seed_idx)
    if idx.ndim != 1 or not np.issubdtype(idx.dtype, np.integer):
        raise InvalidArgumentError(f"seed_idx must be a 1-D integer array, got dtype {idx.dtype} and shape {idx.shape}")
    if len(idx) and (idx.min() < 0 or idx.max() >= len(points)):
        raise InvalidArgumentError(f"seed_idx must lie in [0, {len(points)}), got values from {idx.min()} to {idx.max()}")


class GraphiteExtractor:
    """Describe point-cloud patches with the Graphite network.

    Args:
        weights: a bundled model's name (:func:`~graphite_features.list_models`; None: the
            default model), a path to a weights file, or a
            :class:`~graphite_features.network.GraphiteNet` (copied, so the caller's network is
            left as it was; a bare network carries no settings and describes with
            :data:`~graphite_features.weights.LEGACY_SETTINGS`).
        options: an :class:`~graphite_features.config.ExtractorOptions` (default: its defaults).
        **changes: options to change, by name (``voxel_size=0.025``, ``viewpoint=(0, 0, 0)``, ...):
            every field of :class:`~graphite_features.config.ExtractorOptions`.

    Attributes:
        options: the :class:`~graphite_features.config.ExtractorOptions` it describes with.
        settings: the weights file's :class:`~graphite_features.weights.ModelSettings`.
        metadata: the weights file's metadata (its card, settings and training record).
        model_name: the model's name from its card ("unnamed weights" when it has none).

    Example:
        >>> import numpy as np, graphite_features as gf
        >>> ext = gf.GraphiteExtractor(weights="graphite-objects", patch_radius=0.3, num_seeds=50)
        >>> pts = np.random.default_rng(0).random((500, 3))
        >>> keypoints, descriptors, scores = ext.compute(pts)
        >>> keypoints.shape, descriptors.shape, scores.shape
        ((50, 3), (50, 32), (50,))
    """

    def __init__(self, weights: str | os.PathLike | GraphiteNet | None = None, options: ExtractorOptions | None = None,
                 **changes) -> None:
        if options is not None and not isinstance(options, ExtractorOptions):
            raise InvalidArgumentError(f"options must be an ExtractorOptions, got {type(options).__name__}")
        if isinstance(weights, GraphiteNet):
            self.model, self.metadata = copy.deepcopy(weights), {}
        else:
            self.model, self.metadata = load_weights(weights)
        self.settings: ModelSettings = settings_from_metadata(self.metadata) if self.metadata else LEGACY_SETTINGS
        self.model_name: str = str(self.metadata.get("model", {}).get("name", "unnamed weights"))
        self._configure((options or ExtractorOptions()).with_changes(**changes))

    def _configure(self, options: ExtractorOptions) -> None:
        """Take ``options`` and resolve what depends on the model and the device."""
        self.options = options
        self._device = resolve_device(options.device)
        self.model = self.model.to(self._device).eval()

    @property
    def device(self) -> torch.device:
        """Where the network runs (``options.device`` resolved: ``"auto"`` becomes the GPU or the CPU)."""
        return self._device

    @property
    def batch_size(self) -> int:
        """Patches per forward pass: ``options.batch_size``, or the device's default."""
        if self.options.batch_size is not None:
            return self.options.batch_size
        return CPU_BATCH_SIZE if self._device.type == "cpu" else GPU_BATCH_SIZE

    @property
    def patch_size(self) -> int:
        """Members per patch: ``options.patch_size``, or the model's."""
        return self.settings.patch_size if self.options.patch_size is None else self.options.patch_size

    @property
    def patch_radius(self) -> float | str | None:
        """The patch radius in the cloud's units when it is fixed (a number given, or the model's radius
        in voxels of ``options.voxel_size``); None when it follows each cloud's point spacing (see
        :meth:`radius_for`); ``"knn"`` for nearest-neighbour patches."""
        radius = self.options.patch_radius
        if radius is None and self.options.voxel_size is not None:
            return self.settings.patch_radius_voxels * self.options.voxel_size
        return radius

    def radius_for(self, points: np.ndarray, tree: cKDTree | None = None) -> float | None:
        """The patch radius used on ``points`` (N, 3), in their units (None: nearest-neighbour patches);
        ``tree``, a KD-tree on ``points``, saves building one."""
        radius = self.patch_radius
        if radius is None:
            return self.settings.patch_radius_spacings * point_spacing(points, tree)
        return None if radius == NEAREST_NEIGHBOURS else radius

    def viewpoint_for(self, ps: PointSet) -> np.ndarray | None:
        """The sensor position a cloud is described with: the extractor's, else the cloud's own when
        the model expects one; warns once per model when a model that expects one gets none."""
        if self.options.viewpoint is not None:
            return self.options.sensor
        if self.settings.expects_viewpoint:
            if ps.viewpoint is not None:
                return ps.viewpoint
            if self.model_name not in _warned_no_viewpoint:
                _warned_no_viewpoint.add(self.model_name)
                warn(f"model {self.model_name!r} was trained with frames facing the sensor, and this cloud carries no sensor "
                     "position: each patch frame is signed from its shape instead, which registers fewer scan pairs (see the "
                     "model card). Pass viewpoint=(x, y, z), e.g. (0, 0, 0) for a scan in its sensor's frame; this warning is "
                     "shown once per model")
        return None

    def replace(self, **changes) -> GraphiteExtractor:
        """A new extractor with the same network and weights metadata, some options changed (by name).

        The network is shared, not copied, unless ``device`` changes (then the copy moves).
        """
        options = self.options.with_changes(**changes)
        new = copy.copy(self)
        if resolve_device(options.device) != self._device:
            new.model = copy.deepcopy(self.model)
        new._configure(options)
        return new

    def __repr__(self) -> str:
        version = self.metadata.get("model", {}).get("version")
        radius = self.patch_radius
        if radius is None:
            where = f"{self.settings.patch_radius_spacings:g} point spacings"
        elif radius == NEAREST_NEIGHBOURS:
            where = "nearest neighbours"
        elif self.options.patch_radius is None:
            where = f"{self.settings.patch_radius_voxels:g} voxels = {radius:g}"
        else:
            where = f"{radius:g}"
        graph = self.model.graph_config
        changed = [f"{f.name}={getattr(self.options, f.name)!r}" for f in dataclasses.fields(ExtractorOptions)
                   if f.name not in ("patch_radius", "patch_size", "device")
                   and getattr(self.options, f.name) != f.default]
        return (f"GraphiteExtractor({self.model_name!r}{f' {version}' if version else ''}: patch radius {where}, "
                f"{self.patch_size} {graph.sampling} members, {graph.frame} frame, device '{self._device}'"
                + "".join(", " + c for c in changed) + ")")

    def prepare(self, pcd) -> PointSet:
        """Validate and copy ``pcd``, estimating normals if it has none (the input is untouched)."""
        ps = as_point_set(pcd, min_points=MIN_CLOUD_POINTS)
        diagonal = float(np.linalg.norm(np.ptp(ps.points, axis=0)))
        if diagonal == 0.0:
            raise InvalidPointCloudError("pcd has all points identical; there is no geometry to describe")
        radius = self.patch_radius
        radius = None if radius == NEAREST_NEIGHBOURS else radius  # None: a radius scaled by the cloud fits it
        if radius is not None and radius > MAX_RADIUS_TO_EXTENT * diagonal:
            raise InvalidArgumentError(
                f"patch_radius={radius:g} is over {MAX_RADIUS_TO_EXTENT:g}x the cloud's size "
                f"(bounding-box diagonal {diagonal:g}); are the units right (mm vs m)? Use a radius near "
                f"{diagonal / 10:g}, or patch_radius={NEAREST_NEIGHBOURS!r} for nearest-neighbour patches")
        if radius is not None and radius > diagonal:
            warnings.warn(f"patch_radius={radius:g} exceeds the cloud's bounding-box diagonal {diagonal:g}: "
                          "every patch spans the whole cloud", GraphiteWarning, stacklevel=3)
        if ps.normals is None:
            ps = PointSet(ps.points, estimate_normals(ps.points, max_nn=self.options.normal_max_nn), ps.viewpoint)
        return ps

    def compute(self, pcd, seeds=None, *, progress=None) -> GraphiteFeatures:
        """Describe the patches around ``seeds`` of ``pcd``.

        Args:
            pcd: any supported cloud (Open3D legacy or tensor cloud, (N, 3)/(N, 6) array, trimesh
                object, file path). Not modified. Needs at least 16 points.
            seeds: None (``num_seeds`` by ``seed_method``), an int count, ``"all"``, or indices.
            progress: optional callable ``progress(done, total)`` called after each batch of
                patches (e.g. a tqdm bar's update), for long runs.

        Returns:
            GraphiteFeatures (unpacks as ``keypoints, descriptors, scores``). The scores say how
            curved each patch is, not whether it will match: they are not a detector, and
            choosing patches by them registers fewer pairs than farthest-point seeds (see
            :class:`GraphiteFeatures`).

        Raises:
            InvalidPointCloudError: bad cloud. InvalidArgumentError: bad seeds.
        """
        return self._compute(pcd, seeds, progress, keypoints=True)

    def compute_descriptors(self, pcd, seeds=None, *, progress=None) -> np.ndarray:
        """Descriptors only, (S, 32) float32: faster than :meth:`compute`, which also runs the keypoint layers.

        Skips the keypoint layers and the score head; the descriptors equal those of
        :meth:`compute` for the same ``pcd`` and ``seeds`` (arguments as there). Row i
        describes the patch around seed i, e.g. ``seeds=idx`` gives one row per index.
        """
        return self._compute(pcd, seeds, progress, keypoints=False).descriptors

    def patch_inputs(self, pcd, seeds=None) -> tuple[np.ndarray, np.ndarray]:
        """The network's inputs for the patches around ``seeds`` of ``pcd``, at the first patch radius.

        What an exported model (:func:`graphite_features.export.export_model`) takes: canonical node
        features and their validity, one row per seed in seed order (arguments as :meth:`compute`).

        Returns:
            features (S, P, 6) float32, (x, y, z, a, b, c) of every member in its patch frame (zeros
            in masked slots), and mask (S, P) bool, with P = ``patch_size``.
        """
        with self._threads() as (workers, _):
            ps = self.prepare(pcd)
            o = self.options
            seed_idx = select_seeds(ps.points, seeds, default_count=o.num_seeds, method=o.seed_method, rng_seed=o.seed)
            centre = ps.points.mean(axis=0)
            points = ps.points - centre
            sensor = self.viewpoint_for(ps)
            search = PointIndex(points)
            radius = self.radius_for(points, search.tree)
            radius = radius if radius is None else radius * o.radius_scales[0]
            patches = gather_patches_at_radii(search, points, seed_idx, [radius], self.patch_size, workers=workers,
                                              sampling=self.model.graph_config.sampling)[0]
            feats, _ = canonical_node_features(points, ps.normals, patches, self.model.graph_config.frame,
                                               None if sensor is None else sensor - centre)
        features = np.zeros((len(seed_idx), self.patch_size, 6), dtype=np.float32)
        mask = np.zeros((len(seed_idx), self.patch_size), dtype=bool)
        features[:, :feats.shape[1]], mask[:, :feats.shape[1]] = feats, patches.mask
        return features, mask

    def _compute(self, pcd, seeds, progress, *, keypoints: bool) -> GraphiteFeatures:
        """:meth:`prepare`, seed selection and :meth:`_describe` under one :meth:`_threads` block."""
        with self._threads() as (workers, pool):
            ps = self.prepare(pcd)
            o = self.options
            seed_idx = select_seeds(ps.points, seeds, default_count=o.num_seeds, method=o.seed_method, rng_seed=o.seed)
            return self._describe(ps, seed_idx, progress, keypoints, workers, pool=pool)

    @contextlib.contextmanager
    def _threads(self):
        """A call's thread block on this extractor's thread count (``num_threads``); yields
        ``(workers, pool)``: on the CPU with two or more threads, outside another thread limit,
        a :func:`~graphite_features.threads.one_thread_workers` pool that runs that many batches
        at once (Open3D and the KD-tree on all of them); otherwise no pool, torch and Open3D on
        the count (or the enclosing limit's)."""
        threads = resolve_num_threads(self.options.num_threads)
        if self.device.type == "cpu":
            with one_thread_workers(threads, open3d_threads=threads, name="graphite-batch") as pool:
                if pool is not None:
                    yield threads, pool
                    return
        with limit_threads(threads, open3d=True) as workers:
            yield workers, None

    def describe(self, ps: PointSet, seed_idx: np.ndarray, *, progress=None, keypoints: bool = True,
                 viewpoint=None, joined: bool = True) -> GraphiteFeatures:
        """Describe a prepared cloud (from :meth:`prepare`) at the given seed indices (S,).

        ``progress(done, total)``, if given, is called after each batch of patches.
        ``keypoints=False`` computes descriptors only (keypoints and scores come back None).
        ``viewpoint`` (3,), if given, is the sensor position for this call (over the extractor's).
        ``joined=False`` leaves the k unit descriptors of several ``radius_scales`` side by side as
        they are, each 32-number block of unit length (the default divides the row by sqrt(k), so
        it has unit length); blocks described in separate calls are joined as one call joins them
        by concatenating them and dividing by ``np.float32(np.sqrt(k))``.

        Raises:
            InvalidArgumentError: ``ps`` is not a prepared cloud (float64 (N, 3) points with unit
                (N, 3) normals), or ``seed_idx`` is not 1-D integers in [0, N).
        """
        check_prepared(ps, seed_idx)
        viewpoint = None if viewpoint is None else check_viewpoint(viewpoint)
        with self._threads() as (workers, pool):
            return self._describe(ps, seed_idx, progress, keypoints, workers, viewpoint, pool=pool, joined=joined)

    def _describe(self, ps: PointSet, seed_idx: np.ndarray, progress, keypoints: bool, workers: int,
                  viewpoint: np.ndarray | None = None, pool: Executor | None = None, joined: bool = True) -> GraphiteFeatures:
        """Describe ``seed_idx`` of ``ps``; ``workers`` threads for the KD-tree, and each chunk's
        batches run on ``pool`` where given (the same batches, so the same results, as without)."""
        centre = ps.points.mean(axis=0)
        points = ps.points - centre  # keeps float32 precision for far-from-origin scans
        sensor = self.viewpoint_for(ps) if viewpoint is None else viewpoint
        viewpoint = None if sensor is None else sensor - centre
        search = PointIndex(points)
        tree = search.tree
        radius = self.radius_for(points, tree)
        radii = [radius] if radius is None else [radius * scale for scale in self.options.radius_scales]
        s, dim = len(seed_idx), self.model.config.descriptor_dim
        desc = np.empty((s, dim * len(radii)), dtype=np.float32)
        scores = np.empty(s, dtype=np.float32)
        kp_idx = np.empty(s, dtype=np.int64)
        done, total = 0, s * len(radii)
        with torch.inference_mode():
            for start in range(0, s, _GATHER_CHUNK):
                chunk = seed_idx[start:start + _GATHER_CHUNK]
                with record_function("graphite.gather"):
                    chunk_patches = self._gather(search, points, chunk, radii, workers, pool)
                for r_i, (r, patches) in enumerate(zip(radii, chunk_patches)):
                    if start == 0 and r_i == 0:
                        self._check_density(tree, points, patches, r)
                    # Similar-sized patches share a batch, so the padded width P stays small.
                    order = np.argsort(patches.mask.sum(axis=1), kind="stable")
                    with_keypoints = keypoints and r_i == 0
                    batches = [order[b0:b0 + self.batch_size] for b0 in range(0, len(chunk), self.batch_size)]

                    def forward(sel, patches=patches, with_keypoints=with_keypoints):
                        with torch.inference_mode():  # thread-local: the pool's threads need their own
                            return self._forward(points, ps.normals, patches, sel, with_keypoints, viewpoint)

                    for sel, (d, sc, kp) in zip(batches, map(forward, batches) if pool is None else pool.map(forward, batches)):
                        desc[start + sel, r_i * dim:(r_i + 1) * dim] = d
                        if with_keypoints:
                            scores[start + sel], kp_idx[start + sel] = sc, kp
                        done += len(sel)
                        if progress is not None:
                            progress(done, total)
        if len(radii) > 1 and joined:
            desc /= np.float32(np.sqrt(len(radii)))  # unit descriptors side by side: unit length again
        if not keypoints:
            return GraphiteFeatures(keypoints=None, descriptors=desc, scores=None, seeds=seed_idx.copy(), keypoint_indices=None)
        return GraphiteFeatures(
            keypoints=ps.points[kp_idx].copy(), descriptors=desc, scores=scores,
            seeds=seed_idx.copy(), keypoint_indices=kp_idx,
        )

    def _gather(self, search: PointIndex, points: np.ndarray, seeds: np.ndarray, radii: list, workers: int,
                pool: Executor | None) -> list[Patches]:
        """:func:`~graphite_features.patches.gather_patches_at_radii` of ``seeds`` (S,), on ``pool``'s
        ``workers`` threads in equal parts where S is large enough (each patch depends on its seed
        alone, so the parts give the same patches as one call)."""
        sampling = self.model.graph_config.sampling
        if pool is None or len(seeds) < 2 * _PARALLEL_GATHER_MIN:
            return gather_patches_at_radii(search, points, seeds, radii, self.patch_size, workers=workers, sampling=sampling)
        parts = np.array_split(seeds, min(workers, len(seeds) // _PARALLEL_GATHER_MIN))

        def gather(part):
            return gather_patches_at_radii(search, points, part, radii, self.patch_size, workers=1, sampling=sampling)

        answers = list(pool.map(gather, parts))
        return [Patches.concat([answer[r] for answer in answers]) for r in range(len(radii))]

    def _check_density(self, tree: cKDTree, points: np.ndarray, patches: Patches, radius: float | None) -> None:
        """Warn when the patch radius does not suit the cloud's density (first chunk of patches)."""
        if radius is None:
            return
        if np.median(patches.mask.sum(axis=1)) < 4:
            spacing = point_spacing(points, tree)
            warnings.warn(f"patch_radius={radius:g} holds fewer than 4 points in most patches: the points are "
                          f"about {spacing:.3g} apart, so the radius is too small for this cloud (are the units right, "
                          f"mm vs m?); use a radius of about {10 * spacing:.3g}", GraphiteWarning, stacklevel=4)
            return
        full = patches.mask.all(axis=1)
        if full.mean() > 0.5:
            reach = np.linalg.norm(points[patches.index[full, -1]] - points[patches.seeds[full]], axis=1)
            if np.median(reach) < _CROWDED_REACH * radius:
                # The voxel at which patch_size points fill the radius: R / 10 for the default 225 points.
                voxel = radius * 1.5 / np.sqrt(self.patch_size)
                warnings.warn(
                    f"the cloud is too dense for patch_radius={radius:g}: most patches reach their "
                    f"{self.patch_size} points within {np.median(reach):.3g} of the seed, so they describe a much "
                    f"smaller area than the radius; voxel-downsample the cloud to the patches' resolution first, e.g. "
                    f"pcd.voxel_down_sample({voxel:.3g})", GraphiteWarning, stacklevel=4)

    def _forward(self, points, normals, patches: Patches, sel: np.ndarray, keypoints: bool = True, viewpoint=None):
        """Run the network on patches ``sel`` of ``patches``; returns numpy (desc, scores, keypoint idx)
        (the last two None without ``keypoints``)."""
        sub = patches.take(sel)
        with record_function("graphite.frames"):
            feats, _ = canonical_node_features(points, normals, sub, self.model.graph_config.frame, viewpoint)
        feats_t = torch.from_numpy(feats).to(self.device)
        mask_t = torch.from_numpy(sub.mask).to(self.device)
        out = self.model.forward_patches(feats_t, mask_t, keypoints)
        if not keypoints:
            return out.descriptors.cpu().numpy(), None, None
        values = out.values.masked_fill(~mask_t, -1.0)  # sigmoid values are >= 0, so masked slots never win
        best = values.argmax(dim=1).cpu().numpy()
        kp = sub.index[np.arange(len(sel)), best]
        return out.descriptors.cpu().numpy(), out.scores.cpu().numpy(), kp
