"""Cache files that several training runs may write at once."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np


def save_npz_atomic(path: Path, **arrays: np.ndarray) -> None:
    """Write ``arrays`` to ``path`` (an ``.npz``) so that readers never see a partial file.

    Each writer uses its own temporary file in the same folder, then renames it over ``path``:
    two runs building the same cache entry side by side both succeed, and the last rename wins
    (their contents are equal, since cache entries are deterministic from their key).
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.stem + ".", suffix=".tmp.npz", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
