"""The outdoor training set: scenes -> scans along a walk -> pairs by overlap -> matched patches, cached on disk.

The set has the indoor generator's layout (:class:`~graphite_train.scenes.ScanPatchSet`), so
:class:`~graphite_train.scenes.ScanStage` trains on it as it is (``ScanStage(data=OutdoorDataConfig(...))``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from graphite_features.errors import InvalidArgumentError

from ..scenes.dataset import ScanPatchSet, load_or_build_set, scene_patch_rows
from ..scenes.fragments import Fragment
from .cast import LaserRenderer
from .layout import SCENE_KINDS, OutdoorScene, make_scene
from .path import scan_poses
from .returns import LaserReturns
from .scanner import SCANNER_KINDS, Scanner, draw_scanner
from .scans import OUTDOOR_VOXEL, VOXEL_RULES, take_scan

#: Bumped whenever the generator's output changes for the same configuration (invalidates caches).
GENERATOR_VERSION = 1
#: A point of one scan overlaps the other when it lies this many voxels from it under the true pose
#: (the 3DMatch lists' 1.5 voxels).
OVERLAP_VOXELS = 1.5


@dataclass(frozen=True)
class OutdoorDataConfig:
    """What the outdoor generator makes (lengths in metres unless said).

    Attributes:
        num_scenes: scenes, of kind ``scene_kinds[s % len(scene_kinds)]`` for scene s (``layout.SCENE_KINDS``).
        scans_per_scene: scans taken along each scene's walk.
        scanners: (kind, weight, lowest, highest mount) of each scanner kind: each scene's scanner is
            drawn with these weights (``scanner.SCANNER_KINDS``; its settings by ``scanner.draw_scanner``)
            and its mount's height above the ground uniformly between the two heights (m). The tilting
            scanner sits low, as ETH's does (the ground 0.2-0.3 m under the sensor in the gazebo scans);
            the spinning lidar at a vehicle's or backpack's height.
        scan_step: range of the walk's steps between consecutive scans.
        voxel: the scans' voxel. voxel_rule: ``"centroid"`` (the mean of each voxel's returns, as the SDK
            downsamples) or ``"member"`` (one of them, as the 3DMatch fragments were made); ``scans.take_scan``.
        max_range: range of the scanner's reach on a bright target, drawn per scene (``LaserReturns.max_range``).
        noise_scale: the range noise of each scene is ``LaserReturns``'s times a factor drawn here.
        overlap: pairs are kept when their overlap (src into ref, at 1.5 voxels) lies in this range.
        max_pairs_per_scene: at most this many pairs per scene (drawn at random).
        patches_per_pair: random anchor points per pair. patch_size: n.
        radius_voxels: the patch radius of each pair is drawn uniformly in this range, in voxels (so the
            set is scale-free: the models describe at a radius in voxels).
        frame / sampling: the LRF and patch-member rules (``GraphConfig.frame`` / ``.sampling`` of the
            network trained on them); ``"toldi"`` and ``"axial"`` patches face their scan's sensor.
        seed: the data's own seed; None: the training run's.
    """

    num_scenes: int = 24
    scans_per_scene: int = 16
    scene_kinds: tuple[str, ...] = ("park", "forest", "yard")
    scanners: tuple[tuple[str, float, float, float], ...] = (("tilting", 0.75, 0.2, 0.7), ("spinning", 0.25, 1.0, 2.0))
    scan_step: tuple[float, float] = (0.5, 2.0)
    voxel: float = OUTDOOR_VOXEL
    voxel_rule: str = "centroid"
    max_range: tuple[float, float] = (15.0, 22.0)
    noise_scale: tuple[float, float] = (0.7, 1.5)
    overlap: tuple[float, float] = (0.2, 0.95)
    max_pairs_per_scene: int = 24
    patches_per_pair: int = 32
    patch_size: int = 128
    radius_voxels: tuple[float, float] = (12.0, 20.0)
    frame: str = "toldi"
    sampling: str = "spread"
    seed: int | None = None

    def __post_init__(self) -> None:
        if not self.scene_kinds or not all(k in SCENE_KINDS for k in self.scene_kinds):
            raise InvalidArgumentError(f"scene_kinds must be one or more of {sorted(SCENE_KINDS)}, got {self.scene_kinds}")
        if not self.scanners or not all(len(s) == 4 and s[0] in SCANNER_KINDS and s[1] >= 0 and 0 < s[2] <= s[3] for s in self.scanners) \
                or sum(s[1] for s in self.scanners) <= 0:
            raise InvalidArgumentError(f"scanners must be (kind, weight, lowest, highest mount) of kinds {SCANNER_KINDS}, heights "
                                       f"0 < lowest <= highest and a positive total weight, got {self.scanners}")
        for name in ("scan_step", "max_range", "noise_scale", "radius_voxels", "overlap"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi:
                raise InvalidArgumentError(f"{name} must be a range 0 <= min <= max, got {getattr(self, name)}")
        if not self.voxel > 0:
            raise InvalidArgumentError(f"voxel must be positive (m), got {self.voxel}")
        if self.voxel_rule not in VOXEL_RULES:
            raise InvalidArgumentError(f"voxel_rule must be one of {VOXEL_RULES}, got {self.voxel_rule!r}")
        if self.scans_per_scene < 2 or self.num_scenes < 1:
            raise InvalidArgumentError(f"need at least 1 scene and 2 scans a scene, got {self.num_scenes} and {self.scans_per_scene}")

    @classmethod
    def tiny(cls, **changes) -> OutdoorDataConfig:
        """Two small sets of scans (a park, a forest): for tests."""
        base = dict(num_scenes=2, scans_per_scene=4, scene_kinds=("park", "forest"), max_pairs_per_scene=3, patches_per_pair=8,
                    patch_size=64)
        return cls(**{**base, **changes})

    def scanned_by(self, kind: str) -> OutdoorDataConfig:
        """This configuration with every scene scanned by ``kind``, on that kind's mount in ``scanners``."""
        mount = next((s for s in self.scanners if s[0] == kind), None)
        if mount is None:
            raise InvalidArgumentError(f"no {kind!r} scanner in {self.scanners}")
        return dataclasses.replace(self, scanners=((kind, 1.0, *mount[2:]),))

    @property
    def radius(self) -> tuple[float, float]:
        """The patch radius range in metres."""
        return self.radius_voxels[0] * self.voxel, self.radius_voxels[1] * self.voxel

    def load_or_build(self, seed: int, cache_dir: Path, mesh_dir: Path | None = None, progress: bool = False) -> ScanPatchSet:
        """:func:`load_or_build_outdoor_set` of this configuration (``mesh_dir`` is not used)."""
        return load_or_build_outdoor_set(self, seed, cache_dir, progress)


@dataclass
class SceneScans:
    """One scene and its scans (``Fragment``: points and normals in the sensor's frame, the sensor-to-scene pose)."""

    scene: OutdoorScene
    scanner: Scanner
    returns: LaserReturns
    scans: list[Fragment]


def scene_scans(cfg: OutdoorDataConfig, rng: np.random.Generator, index: int, min_points: int = 1000) -> SceneScans:
    """Scene ``index`` of the set and its scans along a walk, drawn with ``rng``; scans of fewer than ``min_points`` points are dropped."""
    scene = make_scene(rng, cfg.scene_kinds[index % len(cfg.scene_kinds)])
    weights = np.array([s[1] for s in cfg.scanners])
    kind, _, low, high = cfg.scanners[int(rng.choice(len(weights), p=weights / weights.sum()))]
    scanner = draw_scanner(rng, kind)
    k = rng.uniform(*cfg.noise_scale)
    returns = LaserReturns(max_range=rng.uniform(*cfg.max_range), sigma_0=LaserReturns.sigma_0 * k, sigma_per_m=LaserReturns.sigma_per_m * k)
    renderer = LaserRenderer(scene.mesh)
    scans = [take_scan(renderer, scene, P, scanner, returns, rng, cfg.voxel, cfg.voxel_rule)
             for P in scan_poses(scene, rng, cfg.scans_per_scene, height=(low, high), step=cfg.scan_step)]
    return SceneScans(scene=scene, scanner=scanner, returns=returns, scans=[s for s in scans if len(s.points) >= min_points])


def build_outdoor_set(cfg: OutdoorDataConfig, seed: int, progress: bool = False) -> ScanPatchSet:
    """Generate the set (deterministic from ``cfg.seed``, else ``seed``): one generator per scene, seeded by (seed, scene)."""
    seed = cfg.seed if cfg.seed is not None else seed
    rows = []
    for s in tqdm(range(cfg.num_scenes), desc="outdoor scenes", disable=not progress, leave=False):
        rng = np.random.default_rng([seed, s])
        scans = scene_scans(cfg, rng, s).scans
        rows += scene_patch_rows(scans, rng, s, overlap=cfg.overlap, max_pairs=cfg.max_pairs_per_scene, count=cfg.patches_per_pair,
                                 radius=cfg.radius, patch_size=cfg.patch_size, frame=cfg.frame, sampling=cfg.sampling,
                                 voxel=cfg.voxel, overlap_radius=OVERLAP_VOXELS * cfg.voxel)
    return ScanPatchSet.concatenate(rows)


def cache_path(cfg: OutdoorDataConfig, seed: int, cache_dir: Path) -> Path:
    """Cache file name: a hash of everything that determines the set."""
    seed = cfg.seed if cfg.seed is not None else seed
    key = json.dumps({"cfg": dataclasses.asdict(cfg), "seed": seed, "v": GENERATOR_VERSION}, sort_keys=True)
    return Path(cache_dir) / f"outdoor-{hashlib.sha1(key.encode()).hexdigest()[:12]}.npz"


def load_or_build_outdoor_set(cfg: OutdoorDataConfig, seed: int, cache_dir: Path, progress: bool = False) -> ScanPatchSet:
    """The set from ``cache_dir`` if built before with the same settings, else build and cache it."""
    return load_or_build_set(cache_path(cfg, seed, cache_dir), lambda: build_outdoor_set(cfg, seed, progress))
