"""The bundled models: named weights files inside the package, each carrying the settings it was evaluated with.

A model is loaded by name (``GraphiteExtractor(weights="graphite-objects")``) from
``graphite_features/data/<name>.pt``; nothing is ever downloaded. Every file holds, besides the
network, its card (``metadata["model"]``: name, version, what it was trained on, the inputs it
expects, headline figures, the training command) and its inference settings
(``metadata["inference"]``, :class:`ModelSettings`): the extractor, ``register``, the drop-in and
the command line take the patch radius, patch size and sensor rule from there unless the caller
overrides them, so a file describes as it was evaluated. The member sampling and frame rule live
in the file's :class:`~graphite_features.config.GraphConfig`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib.resources
from dataclasses import dataclass
from pathlib import Path

from .errors import InvalidArgumentError, WeightsError, check_positive, check_positive_int, check_radius_scales

#: Bundled models, in the order ``graphite models`` lists them; the first is the default.
MODEL_NAMES = ("graphite-scans", "graphite-objects")
DEFAULT_MODEL = MODEL_NAMES[0]


@dataclass(frozen=True)
class ModelSettings:
    """How a weights file describes: saved as ``metadata["inference"]``.

    Attributes:
        patch_radius_voxels: patch radius in voxels, used when the voxel size is known
            (``register``'s ``voxel_size``, the extractor's ``voxel_size``).
        patch_radius_spacings: patch radius in point spacings
            (:func:`~graphite_features.patches.point_spacing`), used when no voxel size is given:
            the radius then follows the cloud's own scale.
        patch_size: patch members n.
        expects_viewpoint: the frames were trained facing the sensor; without a sensor position the
            extractor warns once and signs each frame from the patch's shape.
        voxel_size: the voxel the model was evaluated at, in metres (informational; None: unitless).
        register_radius_scales: the patch radii :func:`~graphite_features.register` describes with
            this model, as multiples of its patch radius, side by side
            (``RegistrationConfig.graphite_radius_scales`` overrides it): ``(1.0, 0.75, 0.5)`` for
            graphite-scans, ``(1.0,)`` (one radius) for a file that does not say.
    """

    patch_radius_voxels: float = 10.0
    patch_radius_spacings: float = 12.0
    patch_size: int = 225
    expects_viewpoint: bool = False
    voxel_size: float | None = None
    register_radius_scales: tuple[float, ...] = (1.0,)

    def __post_init__(self) -> None:
        check_positive("ModelSettings.patch_radius_voxels", self.patch_radius_voxels)
        check_positive("ModelSettings.patch_radius_spacings", self.patch_radius_spacings)
        check_positive_int("ModelSettings.patch_size", self.patch_size, minimum=2)
        if self.voxel_size is not None:
            check_positive("ModelSettings.voxel_size", self.voxel_size)
        # a weights file stores the scales as a list; the settings are frozen and hashable
        object.__setattr__(self, "register_radius_scales",
                           check_radius_scales("ModelSettings.register_radius_scales", self.register_radius_scales))

    def to_dict(self) -> dict:
        """Plain-Python form for a weights file's metadata."""
        return {**dataclasses.asdict(self), "register_radius_scales": list(self.register_radius_scales)}

    @classmethod
    def from_dict(cls, d: dict) -> ModelSettings:
        """Inverse of :meth:`to_dict`; unknown keys raise InvalidArgumentError."""
        unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise InvalidArgumentError(f"unknown ModelSettings fields {sorted(unknown)}")
        return cls(**d)


#: Settings of a file without ``metadata["inference"]`` (files written before named models): register's 10 voxels.
LEGACY_SETTINGS = ModelSettings()


def list_models() -> list[str]:
    """Names of the bundled models, the default first."""
    return list(MODEL_NAMES)


def model_path(name: str) -> Path:
    """Path of a bundled model's file.

    Raises:
        WeightsError: ``name`` is not a bundled model (the message lists the names).
    """
    if name not in MODEL_NAMES:
        raise WeightsError(f"unknown model {name!r}; bundled models: {', '.join(MODEL_NAMES)} (or give a weights file path)")
    return Path(str(importlib.resources.files("graphite_features") / "data" / f"{name}.pt"))


def is_model_name(weights) -> bool:
    """True when ``weights`` names a model rather than a file: a string with no path separator or suffix."""
    return isinstance(weights, str) and "/" not in weights and "\\" not in weights and not Path(weights).suffix


def settings_from_metadata(metadata: dict) -> ModelSettings:
    """The :class:`ModelSettings` a file's metadata holds (:data:`LEGACY_SETTINGS` when it holds none).

    Raises:
        WeightsError: the settings are malformed.
    """
    d = metadata.get("inference")
    if d is None:
        return LEGACY_SETTINGS
    try:
        return ModelSettings.from_dict(dict(d))
    except (InvalidArgumentError, TypeError, ValueError) as exc:
        raise WeightsError(f"the weights file's inference settings are malformed: {exc}") from exc


def file_sha256(path: str | Path) -> str:
    """SHA-256 of a file's bytes (what ``graphite models`` prints)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
