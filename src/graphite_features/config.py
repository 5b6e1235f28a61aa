"""Typed, frozen configuration sections. Change values with :func:`dataclasses.replace`."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from .errors import InvalidArgumentError, check_positive, check_positive_int, check_radius_scales

#: Local-reference-frame rules (see :func:`graphite_features.patches.local_reference_frames`).
FRAMES = ("shot", "toldi", "axial")
#: Patch-member rules (see :func:`graphite_features.patches.gather_patches`).
SAMPLINGS = ("nearest", "spread")


@dataclass(frozen=True)
class PatchConfig:
    """How patches are cut around seeds.

    Attributes:
        radius: patch radius in the cloud's units (metres for scans), or ``"model"`` (the
            default): the model's own radius at the cloud's scale (see
            :class:`~graphite_features.models.ModelSettings`). None makes every patch the
            ``num_points`` nearest neighbours, scaled by the farthest.
        num_points: points per patch, n (the bundled models': 225). Patches with fewer points
            are masked (never padded with outside points).
    """

    radius: float | str | None = "model"
    num_points: int = 225

    def __post_init__(self) -> None:
        if isinstance(self.radius, str):
            if self.radius != "model":
                raise InvalidArgumentError(f"PatchConfig.radius must be a number, None or 'model', got {self.radius!r}")
        elif self.radius is not None:
            check_positive("PatchConfig.radius", self.radius)
        check_positive_int("PatchConfig.num_points", self.num_points, minimum=2)


@dataclass(frozen=True)
class GraphConfig:
    """The input rules the network was trained with (patch members, frame, graph); saved inside weights files.

    Attributes:
        edge_factor: graph edges join points closer than ``edge_factor`` times the patch's
            median nearest-neighbour spacing ("r follows the point resolution").
        frame: the patches' local reference frame, one of :data:`FRAMES`: ``"shot"`` (both
            axes from the weighted covariance, signs by majority vote; files without the field)
            or ``"toldi"`` (z from the covariance, x from the height-weighted projections), or
            ``"axial"`` (z as ``"toldi"``, no x: the network sees only features that no rotation
            about z changes, see :func:`~graphite_features.model.azimuth_invariant_features`).
        sampling: how a patch's ``num_points`` members are chosen, one of :data:`SAMPLINGS`:
            ``"nearest"`` (the nearest inside the radius; files without the field) or ``"spread"``
            (spread over the whole ball, so dense clouds keep the radius's support).
    """

    edge_factor: float = 2.0
    frame: str = "shot"
    sampling: str = "nearest"

    def __post_init__(self) -> None:
        check_positive("GraphConfig.edge_factor", self.edge_factor)
        if self.frame not in FRAMES:
            raise InvalidArgumentError(f"GraphConfig.frame must be one of {FRAMES}, got {self.frame!r}")
        if self.sampling not in SAMPLINGS:
            raise InvalidArgumentError(f"GraphConfig.sampling must be one of {SAMPLINGS}, got {self.sampling!r}")

    def to_dict(self) -> dict:
        """Plain-Python form for saving in a weights file."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> GraphConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise InvalidArgumentError."""
        unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise InvalidArgumentError(f"unknown GraphConfig fields {sorted(unknown)}")
        return cls(**d)


@dataclass(frozen=True)
class ModelConfig:
    """Architecture of :class:`~graphite_features.model.GraphiteNet`; saved inside weights files.

    Attributes:
        in_features: node features (x, y, z, a, b, c) = 6.
        trunk: (out_features, K) of TAG layers 1-3; the last width feeds the descriptor head.
        keypoint: (out_features, K) of TAG layers 4-6; the last must have width 1.
        score_layer: index in ``keypoint`` whose output feeds the score head (layer 5 -> 1).
        descriptor_hidden: hidden width of the descriptor MLP.
        descriptor_dim: descriptor length l (32).
        negative_slope: slope of the LeakyReLU used after every hidden layer.
    """

    in_features: int = 6
    trunk: tuple[tuple[int, int], ...] = ((8, 1), (16, 2), (32, 3))
    keypoint: tuple[tuple[int, int], ...] = ((16, 3), (8, 2), (1, 1))
    score_layer: int = 1
    descriptor_hidden: int = 64
    descriptor_dim: int = 32
    negative_slope: float = 0.2

    def __post_init__(self) -> None:
        object.__setattr__(self, "trunk", tuple(tuple(int(v) for v in t) for t in self.trunk))
        object.__setattr__(self, "keypoint", tuple(tuple(int(v) for v in t) for t in self.keypoint))
        for name, layers in (("trunk", self.trunk), ("keypoint", self.keypoint)):
            if not layers or any(len(t) != 2 or t[0] < 1 or t[1] < 1 for t in layers):
                raise InvalidArgumentError(f"ModelConfig.{name} must be non-empty (out_features>=1, K>=1) pairs, got {layers}")
        if self.keypoint[-1][0] != 1:
            raise InvalidArgumentError(f"ModelConfig.keypoint must end with width 1, got {self.keypoint}")
        if not 0 <= self.score_layer < len(self.keypoint) - 1:
            raise InvalidArgumentError(f"ModelConfig.score_layer must index a hidden keypoint layer, got {self.score_layer}")
        check_positive_int("ModelConfig.in_features", self.in_features)
        check_positive_int("ModelConfig.descriptor_hidden", self.descriptor_hidden)
        check_positive_int("ModelConfig.descriptor_dim", self.descriptor_dim)

    def to_dict(self) -> dict:
        """Plain-Python form (lists and numbers) for saving in a weights file."""
        d = dataclasses.asdict(self)
        d["trunk"] = [list(t) for t in self.trunk]
        d["keypoint"] = [list(t) for t in self.keypoint]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> ModelConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise InvalidArgumentError."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise InvalidArgumentError(f"unknown ModelConfig fields {sorted(unknown)}")
        return cls(**d)


@dataclass(frozen=True)
class RegistrationConfig:
    """Defaults of :func:`~graphite_features.registration.register`, as multiples of the voxel size.

    Attributes:
        normal_radius_factor / normal_max_nn: normal estimation (Open3D tutorial: 2 v, 30).
        patch_radius_factor: Graphite patch radius = factor * voxel; None (default): the model's
            own radius in voxels (``ModelSettings.patch_radius_voxels``: 16 for graphite-scans,
            10 for graphite-objects).
        fpfh_radius_factor / fpfh_max_nn: FPFH search (Open3D tutorial: 5 v, 100).
        num_seeds: patches described per cloud with FPFH (3DMatch convention: 5000).
        graphite_num_seeds: patches per cloud of ``register``'s default Graphite extractor: 1500.
            With the consistency filter, on 90 validation pairs a list, 1500 registered 96.7 / 58.9 %
            (3DMatch / 3DLoMatch) against 96.7 / 54.4 % with 1250 and 96.7 / 45.6 % with 1000
            unfiltered, in 0.9x the latter's time (docs/benchmarks.md).
        graphite_radius_scales: patch radii of the default Graphite extractor, as multiples of
            its patch radius, described side by side (``GraphiteExtractor(radius_scales=)``).
            None (default): the model's own (``ModelSettings.register_radius_scales``): for
            graphite-scans ``(1.0, 0.75, 0.5)``, 16, 12 and 8 voxels, which raise the validation
            scenes' feature-match recall from 77.1 to 86.6 % (3DMatch) and from 24.7 to 35.3 %
            (3DLoMatch) over one radius (version 2.0), for 1.2-1.5x the registration time; ``(1.0,)``
            for graphite-objects. ``(1.0,)``: one radius, faster.
        consistency_filter: before RANSAC, keep only the correspondences the best-supported pose of
            the spatial-consistency filter explains (:func:`~graphite_features.pipeline.filter_consistent`,
            second-order spatial compatibility after SC2-PCR); True (default). On 90 validation pairs a
            list it raised FPFH from 75.6 / 18.9 % to 90.0 / 55.6 % registration recall (3DMatch /
            3DLoMatch) and, with 1500 patches, Graphite to 96.7 / 58.9 % (1000 unfiltered: 96.7 /
            45.6 %), in less time a pair (docs/benchmarks.md). False: RANSAC sees every match.
        consistency_distance_factor: that filter's compatibility and inlier distance = factor * voxel
            (4: 0.1 m at 3DMatch's 2.5 cm, the 3DMatch inlier distance).
        ransac_distance_factor: RANSAC inlier distance = factor * voxel (tutorial: 1.5).
        icp_distance_factor: ICP correspondence distance = factor * voxel.
        max_iteration / confidence: RANSAC stopping criteria (Open3D defaults 100000, 0.999).
        ransac_evaluation_points: Open3D's RANSAC scores every hypothesis on every source point
            (about 10 ms per hypothesis on a 10k-point fragment, most of RANSAC's time); with a
            count (default 2000), it scores them on the correspondences' source points plus that
            many others drawn at random (seeded), and the pose it returns is scored again on the
            whole cloud (:func:`~graphite_features.pipeline.solve_ransac`). On 90 validation pairs
            a list every pair registered as with every point scored, for FPFH and Graphite alike.
            None: every point, as Open3D does.
        edge_length_similarity: CorrespondenceCheckerBasedOnEdgeLength threshold.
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
    max_iteration: int = 100_000
    confidence: float = 0.999
    ransac_evaluation_points: int | None = 2000
    edge_length_similarity: float = 0.9

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if v is None and f.name in ("patch_radius_factor", "graphite_radius_scales", "ransac_evaluation_points"):
                continue
            if f.name == "consistency_filter":
                if not isinstance(v, bool):
                    raise InvalidArgumentError(f"RegistrationConfig.consistency_filter must be True or False, got {v!r}")
                continue
            if f.name == "ransac_evaluation_points":
                check_positive_int(f"RegistrationConfig.{f.name}", v)  # refuses floats and bools too
                continue
            if f.name == "graphite_radius_scales":
                if not isinstance(v, tuple):  # the config is frozen and hashable
                    raise InvalidArgumentError(f"RegistrationConfig.graphite_radius_scales must be a tuple, got {v!r}")
                check_radius_scales(f"RegistrationConfig.{f.name}", v)
                continue
            if isinstance(v, int) and not isinstance(v, bool):
                check_positive_int(f"RegistrationConfig.{f.name}", v)
            else:
                check_positive(f"RegistrationConfig.{f.name}", v)
        if not 0 < self.confidence < 1 or not 0 < self.edge_length_similarity < 1:
            raise InvalidArgumentError("RegistrationConfig.confidence and edge_length_similarity must lie in (0, 1)")


@dataclass(frozen=True)
class GraphiteConfig:
    """All sections together; ``graphite dump-config`` prints the defaults."""

    patch: PatchConfig = field(default_factory=PatchConfig)
    graph: GraphConfig = field(default_factory=GraphConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    registration: RegistrationConfig = field(default_factory=RegistrationConfig)
