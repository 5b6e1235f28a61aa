"""The bundled models: named weights files inside the package, loaded by name, never downloaded.

``GraphiteExtractor(weights="graphite-objects")`` reads ``graphite_features/data/graphite-objects.pt``.
What a file holds (the network, its settings and its card) is described in
:mod:`graphite_features.weights`; ``graphite models`` prints it.
"""

from __future__ import annotations

import hashlib
import importlib.resources
from pathlib import Path

from .errors import WeightsError

#: Bundled models, in the order ``graphite models`` lists them; the first is the default.
MODEL_NAMES = ("graphite-scans", "graphite-objects", "graphite-outdoor")
DEFAULT_MODEL = MODEL_NAMES[0]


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


def file_sha256(path: str | Path) -> str:
    """SHA-256 of a file's bytes (what ``graphite models`` prints)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
