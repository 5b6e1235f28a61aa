"""Versioned weights files: the network, its settings and its card, in one torch file.

Layout (a dict saved with ``torch.save``, read with ``weights_only=True``)::

    format          "graphite-features-weights"
    format_version  2 (version 1 files, without graph_config, are still read)
    model_config    ModelConfig.to_dict()
    graph_config    GraphConfig.to_dict(): the patch-graph rule the weights were trained with
    state_dict      GraphiteNet.state_dict()
    sha256          checksum of the state dict (names, dtypes, shapes and bytes)
    metadata        a dict of plain values: how it was trained (command, seed, steps, losses), and in
                    a packaged model (:func:`package_weights`) also
                    ``inference``  :class:`ModelSettings`: how it describes (radius, members, sensor);
                    ``model``      the card's fields (name, version, summary, inputs, ...);
                    ``card``       the model card's Markdown text.

The extractor, ``register``, the drop-in and the command line take the patch radius, patch size
and sensor rule from ``inference`` unless the caller overrides them, so a file describes as it was
evaluated; ``graphite models`` prints the settings and the card's fields.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

import torch

from .bundled import DEFAULT_MODEL, is_model_name, model_path
from .errors import GraphiteError, InvalidArgumentError, WeightsError, check_positive, check_positive_int, check_radius_scales, from_fields
from .network import GraphConfig, GraphiteNet, ModelConfig

FORMAT_NAME = "graphite-features-weights"
FORMAT_VERSION = 2
#: Versions this release reads: 1 kept its graph rule in ``metadata["edge_factor"]``.
READABLE_VERSIONS = (1, 2)
#: The fields a model card's front matter must give (``metadata["model"]``).
CARD_FIELDS = ("name", "version", "summary", "use_for", "inputs", "trained_on", "recipe", "headline")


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
            (``RegistrationConfig.graphite_radius_scales`` overrides it); ``(1.0,)``, one radius,
            for a file that does not say.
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
        return from_fields(cls, d)


#: Settings of a file without ``metadata["inference"]``: 10-voxel patches of 225 nearest members.
LEGACY_SETTINGS = ModelSettings()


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


def parse_card(text: str) -> dict[str, str]:
    """The front matter of a model card's Markdown: the ``key: value`` lines between two ``---`` lines.

    Raises:
        InvalidArgumentError: no front matter, a malformed line, or a field of :data:`CARD_FIELDS` missing.
    """
    lines = text.splitlines()
    if not lines or lines[0].strip() != "---" or "---" not in (line.strip() for line in lines[1:]):
        raise InvalidArgumentError("a model card starts with front matter: '---', 'key: value' lines, '---'")
    fields: dict[str, str] = {}
    for line in lines[1:]:
        if line.strip() == "---":
            break
        key, sep, value = line.partition(":")
        if not sep or not key.strip() or " " in key.strip():
            raise InvalidArgumentError(f"model card front matter: expected 'key: value', got {line!r}")
        fields[key.strip()] = value.strip()
    missing = [k for k in CARD_FIELDS if not fields.get(k)]
    if missing:
        raise InvalidArgumentError(f"model card front matter lacks {missing}")
    return fields


def bundled_weights_path() -> Path:
    """Path of the default bundled model's file (:data:`~graphite_features.bundled.DEFAULT_MODEL`)."""
    return model_path(DEFAULT_MODEL)


def state_dict_checksum(state_dict: dict[str, torch.Tensor]) -> str:
    """SHA-256 over every tensor's name, dtype, shape and bytes, in sorted name order."""
    h = hashlib.sha256()
    for name in sorted(state_dict):
        t = state_dict[name].detach().cpu().contiguous()
        h.update(name.encode())
        h.update(str(t.dtype).encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(t.numpy().tobytes() if t.dtype != torch.bfloat16 else t.float().numpy().tobytes())
    return h.hexdigest()


def save_weights(model: GraphiteNet, path: str | os.PathLike, metadata: dict | None = None) -> Path:
    """Write ``model`` to ``path`` in the versioned format; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
    payload = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "model_config": model.config.to_dict(),
        "graph_config": model.graph_config.to_dict(),
        "state_dict": state,
        "sha256": state_dict_checksum(state),
        "metadata": dict(metadata or {}),
    }
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)
    return path


def package_weights(model: GraphiteNet, path: str | os.PathLike, *, settings: ModelSettings, card: str | None = None,
                    fields: dict | None = None, metadata: dict | None = None) -> Path:
    """Write a model ready to load by name or path: the network with its settings and its card.

    Args:
        model: the trained network.
        path: the weights file to write.
        settings: how it describes (saved as ``metadata["inference"]``).
        card: the model card's Markdown, front matter first (:func:`parse_card`); its fields are
            saved as ``metadata["model"]`` and the whole text as ``metadata["card"]``.
        fields: without a card, the card's fields to save (at least ``name``).
        metadata: more plain values to keep (how it was trained); ``inference``, ``model`` and
            ``card`` there are replaced.

    Returns:
        The path written.

    Raises:
        InvalidArgumentError: neither a card nor fields with a name, or a malformed card.
    """
    kept = {k: v for k, v in (metadata or {}).items() if k not in ("inference", "model", "card")}
    if card is not None:
        kept.update(model=parse_card(card), card=card)
    elif fields and fields.get("name"):
        kept.update(model=dict(fields))
    else:
        raise InvalidArgumentError("package_weights needs a card, or fields with at least a name")
    return save_weights(model, path, metadata={**kept, "inference": settings.to_dict()})


def load_weights(path: str | os.PathLike | None = None) -> tuple[GraphiteNet, dict]:
    """Load a weights file into a :class:`GraphiteNet` in eval mode on the CPU.

    Args:
        path: a bundled model's name (``graphite_features.list_models()``), a weights file, or
            None for the default model.

    Returns:
        (model, metadata).

    Raises:
        WeightsError: an unknown model name; the file is missing, empty, truncated or corrupt, of
            another format version, fails its checksum, or holds a different architecture; the
            message names the file.
    """
    if path is None:
        path = bundled_weights_path()
    elif is_model_name(path) and not Path(path).is_file():
        path = model_path(path)
    path = Path(path)
    where = f"weights file {str(path)!r}"
    if not path.is_file():
        raise WeightsError(f"{where} does not exist")
    version = file_version(path)
    if version[2] == 0:
        raise WeightsError(f"{where} is empty (0 bytes)")
    model, metadata = _read_checked(*version, where)
    return copy.deepcopy(model), copy.deepcopy(metadata)


def file_version(path: str | os.PathLike) -> tuple[str, int, int]:
    """What tells one version of a file on disk from another: (resolved path, modification time in ns, size in bytes)."""
    path = Path(path)
    stat = path.stat()
    return str(path.resolve()), stat.st_mtime_ns, stat.st_size


@functools.lru_cache(maxsize=8)
def _read_checked(path: str, mtime_ns: int, size: int, where: str) -> tuple[GraphiteNet, dict]:
    """A weights file read, checked and built once per version of the file on disk (path, modification time
    and size); callers get copies. Every ``register`` call builds an extractor, and reading, checksumming
    and building the network (torch's module constructors) was most of that."""
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception:  # torch raises many types for corrupt or truncated archives
        # torch's own message is long and may suggest weights_only=False, i.e. running code from the file.
        raise WeightsError(f"{where} is corrupt or truncated, or not a graphite-features weights file "
                           "(it does not load as plain tensors)") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT_NAME:
        raise WeightsError(f"{where} is not a graphite-features weights file")
    version = payload.get("format_version")
    if version not in READABLE_VERSIONS:
        raise WeightsError(f"{where} has format version {version!r}; this graphite_features reads versions {READABLE_VERSIONS}")
    state = payload.get("state_dict")
    if not isinstance(state, dict) or payload.get("sha256") != state_dict_checksum(state):
        raise WeightsError(f"{where} fails its checksum (the file was modified or damaged)")
    try:
        metadata = dict(payload.get("metadata") or {})
        graph = (GraphConfig(edge_factor=float(metadata.get("edge_factor", GraphConfig.edge_factor))) if version == 1
                 else GraphConfig.from_dict(payload["graph_config"]))
        model = GraphiteNet(ModelConfig.from_dict(payload["model_config"]), graph)
        model.load_state_dict(state, strict=True)
    except (GraphiteError, KeyError, TypeError, RuntimeError) as exc:
        raise WeightsError(f"{where} holds an architecture this version cannot build: {exc}") from exc
    return model.eval(), metadata
