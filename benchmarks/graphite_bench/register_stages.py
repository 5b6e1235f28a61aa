"""``register`` on many pairs of few scans: its public stages, with each cloud's description cached.

:func:`graphite_features.register` prepares and describes both clouds of every pair afresh. In a
benchmark whose scans each take part in many pairs, that is most of the time: a 5 cm ETH scan's
full-cloud FPFH takes 10-60 s. Here the same stages of :mod:`graphite_features.pipeline` run with
the arguments ``register`` gives them, but each (cloud, seeds) is described once through a
:class:`~graphite_bench.descriptors.DescriptorCache`, so every pose equals ``register``'s
(``tests/test_bench_eth.py`` checks it on real pairs) and a second run only reads.

A :class:`StageMethod` is one ``features=`` of ``register`` at one voxel, config and sensor position:
``describe(points, indices)`` prepares the raw cloud (``prepare_cloud``) and describes those
indices of the prepared cloud (``describe_cloud``). FPFH describes a whole prepared cloud in one
pass (as ``register`` does before picking its seeds' rows), so its cache entry is the whole cloud
and :meth:`StageMethod.rows` picks rows from it; Graphite's entries are per set of seeds.
"""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import open3d as o3d

from graphite_features.cascade import first_pass_positions
from graphite_features.config import RegistrationConfig
from graphite_features.errors import InvalidArgumentError
from graphite_features.io.conversion import PointSet
from graphite_features.pipeline import (
    describe_cloud,
    pick_seeds,
    prepare_cloud,
)
from graphite_features.registration import default_extractor

from .descriptors import DescriptorCache, GraphiteMethod

reg = o3d.pipelines.registration


class StageMethod:
    """One ``register(features=...)`` at ``voxel`` with ``config`` and the sensor at ``viewpoint``.

    Args:
        features: "fpfh", "graphite" (the default model), a bundled model's name or a weights file.
        voxel: the registration voxel in the clouds' units (metres).
        config: ``register``'s config (default ``RegistrationConfig()``).
        viewpoint: the sensor position (3,) in each cloud's frame, or None.
        label: the method's name in tables (default: ``features``).
    """

    def __init__(self, features: str, voxel: float, config: RegistrationConfig | None = None,
                 viewpoint: tuple[float, float, float] | None = None, label: str | None = None) -> None:
        self.features = features
        self.voxel = float(voxel)
        self.config = config or RegistrationConfig()
        self.viewpoint = None if viewpoint is None else tuple(float(v) for v in viewpoint)
        self.label = label or str(features)
        self.fpfh = features == "fpfh"
        cfg = self.config
        key = {"method": "register-fpfh" if self.fpfh else "register-graphite", "voxel": self.voxel,
               "normal_radius_factor": cfg.normal_radius_factor, "normal_max_nn": cfg.normal_max_nn,
               "viewpoint": None if viewpoint is None else list(self.viewpoint)}
        if self.fpfh:
            self.describer = "fpfh"
            key.update(fpfh_radius_factor=cfg.fpfh_radius_factor, fpfh_max_nn=cfg.fpfh_max_nn, open3d=o3d.__version__)
        else:
            self.describer = default_extractor(self.voxel, None if features == "graphite" else features, config=cfg, num_threads=1)
            key.update({k: v for k, v in GraphiteMethod(self.describer).key().items() if k != "method"},
                       radius_scales=list(self.describer.options.radius_scales))
        self._key = key

    @property
    def name(self) -> str:
        return self.label

    def key(self) -> dict:
        return dict(self._key)

    def first_pass(self) -> StageMethod | None:
        """This method's describer of the cascade's first pass (the extractor at its first radius alone), or
        None where ``register`` runs no first pass (FPFH, the cascade off)."""
        if self.fpfh or not self.config.cascade:
            return None
        one = copy.copy(self)
        one.describer = self.describer.replace(radius_scales=self.describer.options.radius_scales[:1])
        one._key = dict(self._key, radius_scales=list(one.describer.options.radius_scales))
        return one

    def first_pass_seeds(self, prepared: PointSet, seeds: np.ndarray) -> np.ndarray | None:
        """The seeds of the first pass among ``seeds`` (register's), or None when there are no more than it takes."""
        count = self.config.cascade_num_seeds
        return None if len(seeds) <= count else np.asarray(seeds)[first_pass_positions(prepared.points, seeds, count)]

    def prepare(self, points: np.ndarray) -> PointSet:
        """The cloud as ``register`` describes it: ``prepare_cloud`` at the voxel (points (M, 3), unit normals)."""
        return prepare_cloud(points, self.voxel, config=self.config)

    def seeds(self, prepared: PointSet, seed: int) -> np.ndarray:
        """(S,) int64 indices ``register`` describes with this seed (the source gets ``seed``, the target ``seed + 1``)."""
        return pick_seeds(prepared, self.describer, config=self.config, seed=seed)

    def describe(self, points: np.ndarray, indices: np.ndarray) -> np.ndarray:
        """(K, D) float32 descriptors of the prepared ``points`` (N, 3 raw) at ``indices`` (K,) of the prepared cloud."""
        desc, _ = describe_cloud(self.prepare(points), np.asarray(indices), features=self.describer, voxel_size=self.voxel,
                                 config=self.config, viewpoint=None if self.viewpoint is None else np.array(self.viewpoint))
        return np.asarray(desc, dtype=np.float32)

    def rows(self, cache: DescriptorCache, points: np.ndarray, num_prepared: int, indices: np.ndarray) -> tuple[np.ndarray, float]:
        """``(descriptors (K, D), seconds register takes to describe them)`` of ``indices`` into the prepared
        cloud of ``num_prepared`` points: FPFH from the cached whole-cloud entry, Graphite from the entry of
        these indices."""
        if self.fpfh:
            every, seconds = cache.get(self, points, np.arange(num_prepared))
            return every[indices], seconds
        return cache.get(self, points, np.asarray(indices, dtype=np.int64))


def fpfh_config(radius_voxels: float, max_nn: int, base: RegistrationConfig | None = None) -> RegistrationConfig:
    """``base`` (default ``RegistrationConfig()``) with FPFH's radius in voxels and neighbour cap changed."""
    return dataclasses.replace(base or RegistrationConfig(), fpfh_radius_factor=float(radius_voxels), fpfh_max_nn=int(max_nn))


def check_method_labels(methods) -> None:
    """Refuse two methods with one label (their rows would merge)."""
    labels = [m.name for m in methods]
    if len(set(labels)) != len(labels):
        raise InvalidArgumentError(f"two methods share a label: {labels}")
