"""Versioned weights files: the model config, the state dict and a checksum, in one torch file.

Layout (a dict saved with ``torch.save``, read with ``weights_only=True``)::

    format          "graphite-features-weights"
    format_version  2 (version 1 files, without graph_config, are still read)
    model_config    ModelConfig.to_dict()
    graph_config    GraphConfig.to_dict(): the patch-graph rule the weights were trained with
    state_dict      GraphiteNet.state_dict()
    sha256          checksum of the state dict (names, dtypes, shapes and bytes)
    metadata        free-form dict: training command, seed, steps, losses, ...; a bundled model's also
                    holds ``model`` (its card) and ``inference`` (:class:`~graphite_features.models.ModelSettings`)
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import torch

from .config import GraphConfig, ModelConfig
from .errors import GraphiteError, WeightsError
from .model import GraphiteNet
from .models import DEFAULT_MODEL, is_model_name, model_path

FORMAT_NAME = "graphite-features-weights"
FORMAT_VERSION = 2
#: Versions this release reads: 1 kept its graph rule in ``metadata["edge_factor"]``.
READABLE_VERSIONS = (1, 2)


def bundled_weights_path() -> Path:
    """Path of the default bundled model's file (:data:`~graphite_features.models.DEFAULT_MODEL`)."""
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
    if path.stat().st_size == 0:
        raise WeightsError(f"{where} is empty (0 bytes)")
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
    model.eval()
    return model, metadata
