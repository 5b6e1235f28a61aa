"""Descriptor methods for the real-scan benchmarks, and their on-disk cache.

A method describes given keypoints of a whole cloud: Graphite through the SDK's
``GraphiteExtractor.compute_descriptors(points, seeds=idx)``, FPFH through Open3D's
``compute_fpfh_feature`` with normals estimated by the SDK's ``estimate_normals``. Results are
cached as ``.npz`` files keyed by the method's parameters (the network's state-dict checksum and
configs for Graphite), the cloud's bytes and the keypoint indices, so a second run only reads.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import open3d as o3d

from graphite_features.extractor import GraphiteExtractor
from graphite_features.io.conversion import estimate_normals, orient_normals, to_legacy_point_cloud
from graphite_features.weights import state_dict_checksum


@dataclass(frozen=True)
class FpfhMethod:
    """Open3D FPFH at a search radius.

    Attributes:
        radius: FPFH search radius (cloud units, metres for scans).
        max_nn: neighbour cap of the FPFH search (Open3D tutorial: 100).
        normal_radius: normal search radius (the SDK's ``register`` uses 2 voxels).
        normal_max_nn: neighbour cap of the normal search (30, as the SDK).
        viewpoint: None (normals' signs as Open3D leaves them) or the sensor (x, y, z): normals
            are flipped to face it, as PCL and Open3D's ``orient_normals_towards_camera_location`` do.
    """

    radius: float
    normal_radius: float
    max_nn: int = 100
    normal_max_nn: int = 30
    viewpoint: tuple[float, float, float] | None = None

    @property
    def name(self) -> str:
        return f"fpfh r={self.radius:g}"

    def key(self) -> dict:
        key = {"method": "fpfh", "radius": self.radius, "max_nn": self.max_nn,
               "normal_radius": self.normal_radius, "normal_max_nn": self.normal_max_nn, "open3d": o3d.__version__}
        return key if self.viewpoint is None else {**key, "viewpoint": list(self.viewpoint)}

    def describe(self, points: np.ndarray, keypoints: np.ndarray) -> np.ndarray:
        """(K, 33) float32 FPFH of ``points`` (N, 3) at the sorted indices ``keypoints`` (K,)."""
        # Open3D 0.20 returns the rows of compute_fpfh_feature(indices=...) in ascending index
        # order, whatever order the indices came in; sorted keypoints keep rows aligned.
        assert np.all(np.diff(keypoints) > 0), "keypoints must be sorted and unique"
        normals = estimate_normals(points, radius=self.normal_radius, max_nn=self.normal_max_nn)
        if self.viewpoint is not None:
            normals = orient_normals(points, normals, self.viewpoint)
        pcd = to_legacy_point_cloud(points, normals)
        param = o3d.geometry.KDTreeSearchParamHybrid(radius=self.radius, max_nn=self.max_nn)
        feature = o3d.pipelines.registration.compute_fpfh_feature(pcd, param, indices=keypoints.tolist())
        return np.asarray(feature.data).T.astype(np.float32)


def _describing_settings(extractor: GraphiteExtractor) -> dict:
    """The model settings that shape the extractor's descriptors: ``register_radius_scales`` is
    ``register``'s choice of extractor, which the key holds as ``radius_scales`` when it is used."""
    settings = extractor.settings.to_dict()
    del settings["register_radius_scales"]
    return settings


class GraphiteMethod:
    """Graphite descriptors from an extractor (its weights and patch radius), reported as ``label``."""

    def __init__(self, extractor: GraphiteExtractor, label: str = "graphite") -> None:
        self.extractor = extractor
        self.label = label
        self._key = {"method": "graphite", "weights_sha256": state_dict_checksum(extractor.model.state_dict()),
                     "model_config": extractor.model.config.to_dict(), "graph_config": extractor.model.graph_config.to_dict(),
                     "patch_radius": extractor.patch_radius, "patch_size": extractor.patch_size,
                     "normal_max_nn": extractor.options.normal_max_nn, "settings": _describing_settings(extractor)}
        if extractor.options.viewpoint is not None:
            self._key["viewpoint"] = list(extractor.options.viewpoint)
        if extractor.options.radius_scales != (1.0,):  # one radius keeps the keys of the caches written before the option
            self._key["radius_scales"] = list(extractor.options.radius_scales)

    @property
    def name(self) -> str:
        return self.label

    def radius_parts(self) -> list[GraphiteMethod]:
        """One single-radius method per patch radius where the extractor has several, else none.

        The extractor's descriptor at radii r1 ... rk is their single-radius descriptors side by
        side, divided by sqrt(k) (``test_radii_sharing_one_search_describe_as_each_radius_alone``),
        so the cache holds each radius once and composes the rest.
        """
        ext = self.extractor
        if ext.options.radius_scales == (1.0,) or not isinstance(ext.patch_radius, float):
            return []  # one radius, or one that follows each cloud's spacing
        return [GraphiteMethod(ext.replace(patch_radius=ext.patch_radius * s, radius_scales=(1.0,)), self.label)
                for s in ext.options.radius_scales]

    def key(self) -> dict:
        return dict(self._key)

    def describe(self, points: np.ndarray, keypoints: np.ndarray) -> np.ndarray:
        """(K, 32) float32 Graphite descriptors of ``points`` (N, 3) at ``keypoints`` (K,)."""
        return self.extractor.compute_descriptors(points, seeds=keypoints)


class DescriptorCache:
    """Descriptors on disk under ``folder`` (None: no cache), with the seconds each took.

    ``hits`` and ``misses`` count reads and computations since creation.
    """

    def __init__(self, folder: str | Path | None) -> None:
        self.folder = None if folder is None else Path(folder)
        self.hits = 0
        self.misses = 0

    @staticmethod
    def cache_key(method, points: np.ndarray, keypoints: np.ndarray) -> str:
        h = hashlib.sha256(json.dumps(method.key(), sort_keys=True).encode())
        h.update(np.ascontiguousarray(points, dtype=np.float64).tobytes())
        h.update(np.ascontiguousarray(keypoints, dtype=np.int64).tobytes())
        return h.hexdigest()

    def get(self, method, points: np.ndarray, keypoints: np.ndarray) -> tuple[np.ndarray, float]:
        """``(descriptors (K, D) float32, seconds the computation took)``, read from the cache when there.

        A several-radius Graphite method is composed from its radii's entries; its seconds are
        their sum (describing them together shares one neighbour search, so it takes less).
        """
        parts = method.radius_parts() if isinstance(method, GraphiteMethod) else []
        if parts:
            got = [self.get(part, points, keypoints) for part in parts]
            desc = np.concatenate([d for d, _ in got], axis=1)
            desc /= np.float32(np.sqrt(len(parts)))
            return desc, float(sum(t for _, t in got))
        path = None
        if self.folder is not None:
            path = self.folder / method.key()["method"] / f"{self.cache_key(method, points, keypoints)[:32]}.npz"
            if path.is_file():
                with np.load(path) as z:
                    if np.array_equal(z["keypoints"], keypoints):
                        self.hits += 1
                        return z["descriptors"], float(z["seconds"])
        t0 = time.perf_counter()
        desc = method.describe(points, keypoints)
        seconds = time.perf_counter() - t0
        self.misses += 1
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(path.stem + ".tmp.npz")
            np.savez(tmp, descriptors=desc, keypoints=keypoints, seconds=seconds)
            tmp.replace(path)
        return desc, seconds
