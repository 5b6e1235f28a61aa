"""Validation fragments prepared and described exactly as ``register`` describes them, cached on disk.

``register(source, target, voxel_size=v, viewpoint=(0, 0, 0), seed=s)`` prepares each cloud
(:func:`~graphite_features.pipeline.prepare_cloud`), picks the source's patches with seed ``s`` and
the target's with ``s + 1`` (:func:`~graphite_features.pipeline.pick_seeds`) and describes them
(:func:`~graphite_features.pipeline.describe_cloud`) with
:func:`~graphite_features.registration.default_extractor` (Graphite) or FPFH. :class:`Described`
does the same, one fragment and seed at a time, and stores the descriptors under ``folder``, keyed
by everything they depend on: the fragment's bytes, the voxel, the sensor, the seed indices, the
describer (the network's state-dict checksum, its options) and the config's factors. A second run
only reads, so a correspondence-stage variant costs only matching and estimation.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import time
from pathlib import Path

import numpy as np

from graphite_features.cascade import first_pass_positions
from graphite_features.config import RegistrationConfig
from graphite_features.extractor import GraphiteExtractor
from graphite_features.io.conversion import PointSet
from graphite_features.pipeline import describe_cloud, pick_seeds, prepare_cloud
from graphite_features.registration import default_extractor
from graphite_features.threads import limit_threads
from graphite_features.weights import state_dict_checksum

#: The config fields that change what a fragment's descriptors are (the rest act after describing).
DESCRIBING_FIELDS = ("normal_radius_factor", "normal_max_nn", "patch_radius_factor", "fpfh_radius_factor", "fpfh_max_nn",
                     "num_seeds", "graphite_num_seeds", "graphite_radius_scales", "cascade_num_seeds")


@dataclasses.dataclass(frozen=True)
class Description:
    """One described fragment: the prepared cloud, its descriptors (S, D) with the prepared-cloud
    index (S,) of the point each stands for, the seeds (S,) it was picked with, and the seconds
    describing took when it was computed (not when it was read back)."""

    cloud: PointSet
    descriptors: np.ndarray
    indices: np.ndarray
    seeds: np.ndarray
    seconds: float


class Described:
    """Describe fragments as ``register(features=...)`` does at ``voxel`` with the sensor at ``viewpoint``.

    Args:
        features: ``"graphite"`` (the default model), a bundled model's name, or ``"fpfh"``.
        voxel: the voxel in metres. viewpoint: the sensor in each fragment's frame (None: none).
        config: the RegistrationConfig whose describing factors apply (default: the default).
        folder: the cache folder (None: nothing stored).
    """

    def __init__(self, features: str = "graphite", voxel: float = 0.025, viewpoint=(0.0, 0.0, 0.0), *,
                 config: RegistrationConfig | None = None, folder: str | Path | None = None) -> None:
        self.config = config or RegistrationConfig()
        self.voxel = float(voxel)
        self.viewpoint = None if viewpoint is None else np.asarray(viewpoint, dtype=np.float64)
        self.folder = None if folder is None else Path(folder)
        self.features = features
        self.describer: GraphiteExtractor | str = "fpfh" if features == "fpfh" else default_extractor(
            self.voxel, None if features == "graphite" else features, config=self.config, num_threads=1)
        self.hits = self.misses = 0
        self._prepared: dict[str, PointSet] = {}
        self._one_radius: Described | None = None  # the first pass's describer, sharing the prepared clouds
        self._key = self._describer_key()

    def _describer_key(self) -> dict:
        cfg = {name: getattr(self.config, name) for name in DESCRIBING_FIELDS}
        key = {"voxel": self.voxel, "viewpoint": None if self.viewpoint is None else self.viewpoint.tolist(), "config": cfg}
        if isinstance(self.describer, str):
            return {**key, "features": "fpfh"}
        ext = self.describer
        return {**key, "features": "graphite", "weights_sha256": state_dict_checksum(ext.model.state_dict()),
                "options": {k: v for k, v in dataclasses.asdict(ext.options).items() if k not in ("num_threads", "device")}}

    def prepared(self, path: str | Path) -> PointSet:
        """The fragment at ``path`` (an (N, 3) ``.npy``) as ``register`` prepares it (kept in memory)."""
        path = str(path)
        if path not in self._prepared:
            points = np.load(path).astype(np.float64)
            with limit_threads(1, open3d=True):
                self._prepared[path] = prepare_cloud(points, self.voxel, config=self.config)
        return self._prepared[path]

    def seeds(self, path: str | Path, seed: int, scale: int = 1) -> np.ndarray:
        """The patches ``register`` describes in the fragment with seed ``seed`` (``scale`` times as many): (S,) int64."""
        with limit_threads(1, open3d=True):
            return pick_seeds(self.prepared(path), self.describer, config=self.config, seed=seed, scale=scale)

    def first_pass(self, path: str | Path, seed: int) -> Description | None:
        """The cascade's first pass in the fragment as ``register`` describes it (the seeds ``register`` picks with
        ``seed`` at :func:`~graphite_features.cascade.first_pass_positions`, the first radius alone), read from the
        cache when there; None where ``register`` runs no first pass (FPFH, the cascade off, too few seeds)."""
        seeds = self.seeds(path, seed)
        if isinstance(self.describer, str) or not self.config.cascade or len(seeds) <= self.config.cascade_num_seeds:
            return None
        if self._one_radius is None:
            self._one_radius = copy.copy(self)
            self._one_radius.describer = self.describer.replace(radius_scales=self.describer.options.radius_scales[:1])
            self._one_radius._key = self._one_radius._describer_key()
        picked = seeds[first_pass_positions(self.prepared(path).points, seeds, self.config.cascade_num_seeds)]
        return self._one_radius.describe(path, seed, seeds=picked)

    def describe(self, path: str | Path, seed: int, seeds: np.ndarray | None = None) -> Description:
        """The fragment described at ``seeds`` (None: those ``register`` picks with ``seed``), read from the cache when there."""
        ps = self.prepared(path)
        seeds = self.seeds(path, seed) if seeds is None else np.asarray(seeds, dtype=np.int64)
        file = None
        if self.folder is not None:
            h = hashlib.sha256(json.dumps(self._key, sort_keys=True).encode())
            h.update(np.ascontiguousarray(ps.points).tobytes())
            h.update(np.ascontiguousarray(seeds).tobytes())
            file = self.folder / self._key["features"] / f"{Path(path).parent.name}_{Path(path).stem}_{h.hexdigest()[:24]}.npz"
            if file.is_file():
                with np.load(file) as z:
                    self.hits += 1
                    return Description(ps, z["descriptors"], z["indices"], seeds, float(z["seconds"]))
        t0 = time.perf_counter()
        with limit_threads(1, open3d=True):
            desc, idx = describe_cloud(ps, seeds, features=self.describer, voxel_size=self.voxel, config=self.config,
                                       viewpoint=self.viewpoint)
        seconds = time.perf_counter() - t0
        self.misses += 1
        if file is not None:
            file.parent.mkdir(parents=True, exist_ok=True)
            tmp = file.with_name(file.stem + ".tmp.npz")
            np.savez(tmp, descriptors=desc, indices=idx, seconds=seconds)
            tmp.replace(file)
        return Description(ps, desc, idx, seeds, seconds)
