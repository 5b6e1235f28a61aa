"""The scan-like training set: rooms -> fragments -> pairs -> matched patches, cached on disk."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from tqdm.auto import tqdm

from graphite_features.errors import InvalidArgumentError

from ..cache import save_npz_atomic
from ..meshes import load_unit_mesh, read_mesh_split
from .camera import Intrinsics
from .fragments import Fragment, room_fragments
from .fusion import FRAGMENT_VOXEL
from .layout import CLUTTER_COUNT, FURNITURE_COUNT, ROOM_KINDS, make_room
from .noise import DepthNoise
from .pairs import OVERLAP_RADIUS, PairPatches, pair_patches, select_pairs, transform

#: Bumped whenever the generator's output changes for the same configuration (invalidates caches).
GENERATOR_VERSION = 2


@dataclass(frozen=True)
class ScanDataConfig:
    """What the generator makes (lengths in metres).

    Attributes:
        num_scenes: rooms. fragments_per_scene / frames_per_fragment: trajectory stretches per room
            and depth frames fused into each. width / height: depth image size (pixels).
        overlap: pairs are kept when their overlap (src into ref) lies in this range.
        max_pairs_per_scene: at most this many pairs per room (drawn at random).
        patches_per_pair: random anchor points per pair. patch_size: n.
        radius: the patch radius of each pair is drawn uniformly in this range (m).
        noise_scale: the axial noise of each room is the sensor model's times a factor drawn here.
        held_out_fraction: share of the mesh folder kept out of the clutter (the held-out objects); the
            split is the committed manifest (``graphite_train.meshes``) and this must be its share, 0.25.
        furniture / clutter: inclusive ranges of the number of furniture pieces and clutter objects per room.
        drift: tracking drift of the fusion, metres and degrees per frame (standard deviation per
            axis of a random walk; (0, 0): frames fused at their true poses).
        depth_bias: each room's sensor gets a smooth relative depth error (``DepthNoise.bias_sd``)
            drawn uniformly in this range; (0, 0): none, and nothing drawn.
        room_kinds: the kinds of room (``layout.ROOM_KINDS``: their furniture), taken in turn, room
            s of kind ``room_kinds[s % len(room_kinds)]``; ``("mixed",)``: the shipped generator's.
        frame: the LRF rule of the patches (``GraphConfig.frame`` of the network trained on them);
            ``"toldi"`` and ``"axial"`` patches face their fragment's first camera, as 3DMatch fragments are described.
        sampling: the patch-member rule (``GraphConfig.sampling``).
    """

    num_scenes: int = 48
    fragments_per_scene: int = 10
    frames_per_fragment: int = 6
    width: int = 160
    height: int = 120
    overlap: tuple[float, float] = (0.1, 0.9)
    max_pairs_per_scene: int = 16
    patches_per_pair: int = 32
    patch_size: int = 225
    radius: tuple[float, float] = (0.15, 0.30)
    noise_scale: tuple[float, float] = (0.7, 1.5)
    held_out_fraction: float = 0.25
    furniture: tuple[int, int] = FURNITURE_COUNT
    clutter: tuple[int, int] = CLUTTER_COUNT
    drift: tuple[float, float] = (0.0, 0.0)
    depth_bias: tuple[float, float] = (0.0, 0.0)
    room_kinds: tuple[str, ...] = ("mixed",)
    frame: str = "shot"
    sampling: str = "nearest"

    def __post_init__(self) -> None:
        for name in ("furniture", "clutter"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi:
                raise InvalidArgumentError(f"{name} must be a range 0 <= min <= max, got {getattr(self, name)}")
        if len(self.drift) != 2 or not all(np.isfinite(d) and d >= 0 for d in self.drift):
            raise InvalidArgumentError(f"drift must be two finite non-negative numbers (m, deg per frame), got {self.drift}")
        if len(self.depth_bias) != 2 or not all(np.isfinite(b) for b in self.depth_bias) \
                or not 0 <= self.depth_bias[0] <= self.depth_bias[1] < 0.1:
            raise InvalidArgumentError(f"depth_bias must be a range 0 <= min <= max < 0.1 (relative depth error), got {self.depth_bias}")
        if self.width < 16 or self.height < 12:
            raise InvalidArgumentError(f"the depth image must be at least 16x12 pixels, got {self.width}x{self.height}")
        if not self.room_kinds or not all(k in ROOM_KINDS for k in self.room_kinds):
            raise InvalidArgumentError(f"room_kinds must be one or more of {sorted(ROOM_KINDS)}, got {self.room_kinds}")
        if self.frames_per_fragment < 1:
            raise InvalidArgumentError(f"frames_per_fragment must be at least 1, got {self.frames_per_fragment}")

    @classmethod
    def tiny(cls, **changes) -> ScanDataConfig:
        """A few small rooms at 80x60: for tests."""
        base = dict(num_scenes=2, fragments_per_scene=6, frames_per_fragment=3, width=80, height=60,
                    max_pairs_per_scene=4, patches_per_pair=8, patch_size=64)
        return cls(**{**base, **changes})

    def load_or_build(self, seed: int, cache_dir: Path, mesh_dir: Path | None = None, progress: bool = False) -> ScanPatchSet:
        """:func:`load_or_build_scan_set` of this configuration (what :class:`~graphite_train.scenes.ScanStage` calls)."""
        return load_or_build_scan_set(self, seed, cache_dir, mesh_dir, progress)


@dataclass
class ScanPatchSet:
    """S matched patch pairs, padded to width P (geometry stored as float16 to halve the cache).

    Attributes:
        anchor_feats / pos_feats: (S, P, 6) canonical features of the src and ref patches.
        anchor_mask / pos_mask: (S, P) bool validity.
        anchor_xyz: (S, P, 3) anchor members mapped into ref's frame, relative to the positive's
            seed, in patch radii. pos_xyz: (S, P, 3) positive members, same frame and units.
        pos_axis: (S, 3) float32 z axis of each positive's LRF (ref frame).
        seeds_world: (S, 3) float32 positive seeds in the room's frame (m).
        scene: (S,) int32 room index. radius: (S,) float32 patch radius (m).
    """

    anchor_feats: np.ndarray
    anchor_mask: np.ndarray
    anchor_xyz: np.ndarray
    pos_feats: np.ndarray
    pos_mask: np.ndarray
    pos_xyz: np.ndarray
    pos_axis: np.ndarray
    seeds_world: np.ndarray
    scene: np.ndarray
    radius: np.ndarray

    def __len__(self) -> int:
        return len(self.scene)

    def arrays(self) -> dict[str, np.ndarray]:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    @classmethod
    def concatenate(cls, rows: list[dict[str, np.ndarray]]) -> ScanPatchSet:
        """The set of the rows of :func:`patch_rows` (one dict a fragment pair)."""
        if not rows:
            raise RuntimeError("the scan generator produced no patch pairs; enlarge the configuration")
        return cls(**{f.name: np.concatenate([r[f.name] for r in rows]) for f in dataclasses.fields(cls)})

    @classmethod
    def load(cls, path: Path) -> ScanPatchSet:
        with np.load(path) as z:
            return cls(**{f.name: z[f.name] for f in dataclasses.fields(cls)})


def _pad(arr: np.ndarray, width: int) -> np.ndarray:
    out = np.zeros((arr.shape[0], width) + arr.shape[2:], dtype=arr.dtype)
    out[:, : min(width, arr.shape[1])] = arr[:, :width]
    return out


def patch_rows(pp: PairPatches, ref: Fragment, scene: int, width: int) -> dict[str, np.ndarray]:
    """The :class:`ScanPatchSet` fields of one pair's matched patches (``ref``: the positives' fragment), padded to ``width``."""
    n = len(pp.seeds_ref)
    return dict(anchor_feats=_pad(pp.anchor.feats, width).astype(np.float16), anchor_mask=_pad(pp.anchor.mask, width),
                anchor_xyz=_pad(pp.anchor_xyz, width).astype(np.float16), pos_feats=_pad(pp.positive.feats, width).astype(np.float16),
                pos_mask=_pad(pp.positive.mask, width), pos_xyz=_pad(pp.positive_xyz, width).astype(np.float16),
                pos_axis=pp.positive.frames[:, :, 2].astype(np.float32), seeds_world=transform(ref.pose, pp.seeds_ref).astype(np.float32),
                scene=np.full(n, scene, dtype=np.int32), radius=np.full(n, pp.radius, dtype=np.float32))


def scene_patch_rows(frags: list[Fragment], rng: np.random.Generator, scene: int, *, overlap: tuple[float, float], max_pairs: int,
                     count: int, radius: tuple[float, float], patch_size: int, frame: str, sampling: str,
                     voxel: float = FRAGMENT_VOXEL, overlap_radius: float = OVERLAP_RADIUS) -> list[dict[str, np.ndarray]]:
    """Matched patches of one scene's fragments, as :func:`patch_rows`: the pairs whose overlap (at
    ``overlap_radius``) lies in ``overlap``, at most ``max_pairs`` of them drawn, ``count`` patches a pair of a
    radius drawn uniformly in ``radius`` (m), seeds matched within ``voxel``."""
    pairs = select_pairs(frags, overlap, radius=overlap_radius)
    if len(pairs) > max_pairs:
        pairs = [pairs[i] for i in np.sort(rng.choice(len(pairs), max_pairs, replace=False))]
    rows = []
    for i, j, _ in pairs:
        pp = pair_patches(frags[i], frags[j], rng, count=count, radius=float(rng.uniform(*radius)), patch_size=patch_size,
                          voxel=voxel, frame=frame, sampling=sampling)
        if pp is not None:
            rows.append(patch_rows(pp, frags[i], scene, patch_size))
    return rows


def load_or_build_set(path: Path, build: Callable[[], ScanPatchSet]) -> ScanPatchSet:
    """The set cached at ``path``, else ``build()``'s, cached there."""
    if path.is_file():
        return ScanPatchSet.load(path)
    data = build()
    save_npz_atomic(path, **data.arrays())
    return data


def clutter_meshes(mesh_dir: Path | None, held_out_fraction: float) -> list[trimesh.Trimesh]:
    """The training meshes of the committed split (:func:`graphite_train.meshes.read_mesh_split`), unit-normalised."""
    if mesh_dir is None:
        return []
    train = read_mesh_split(mesh_dir, held_out_fraction=held_out_fraction).train
    return [load_unit_mesh(p) for p in train]


def build_scan_set(cfg: ScanDataConfig, seed: int, mesh_dir: Path | None = None, progress: bool = False) -> ScanPatchSet:
    """Generate the set (deterministic from ``seed``): one generator per room, seeded by (seed, room)."""
    meshes = clutter_meshes(mesh_dir, cfg.held_out_fraction)
    intr = Intrinsics(width=cfg.width, height=cfg.height)
    rows = []
    for s in tqdm(range(cfg.num_scenes), desc="scan scenes", disable=not progress, leave=False):
        rng = np.random.default_rng([seed, s])
        room = make_room(rng, meshes, furniture=cfg.furniture, clutter=cfg.clutter, kind=cfg.room_kinds[s % len(cfg.room_kinds)])
        k = rng.uniform(*cfg.noise_scale)
        bias = rng.uniform(*cfg.depth_bias) if cfg.depth_bias[1] > 0 else 0.0
        noise = DepthNoise(sigma_a=DepthNoise.sigma_a * k, sigma_b=DepthNoise.sigma_b * k, bias_sd=bias)
        frags = room_fragments(room, rng, num_fragments=cfg.fragments_per_scene, frames=cfg.frames_per_fragment,
                               intrinsics=intr, noise=noise, drift=cfg.drift)
        rows += scene_patch_rows(frags, rng, s, overlap=cfg.overlap, max_pairs=cfg.max_pairs_per_scene, count=cfg.patches_per_pair,
                                 radius=cfg.radius, patch_size=cfg.patch_size, frame=cfg.frame, sampling=cfg.sampling)
    return ScanPatchSet.concatenate(rows)


#: Fields added after sets were cached, and their defaults: a set built at a field's default keeps
#: the name it had before the field existed (the field is left out of the key).
_ADDED_LATER = {"depth_bias": (0.0, 0.0), "room_kinds": ("mixed",)}


def cache_path(cfg: ScanDataConfig, seed: int, cache_dir: Path, mesh_names: list[str]) -> Path:
    """Cache file name: a hash of everything that determines the set."""
    fields = dataclasses.asdict(cfg)
    for name, default in _ADDED_LATER.items():
        if fields[name] == default:
            del fields[name]
    key = json.dumps({"cfg": fields, "seed": seed, "meshes": mesh_names, "v": GENERATOR_VERSION}, sort_keys=True)
    return Path(cache_dir) / f"scan-{hashlib.sha1(key.encode()).hexdigest()[:12]}.npz"


def load_or_build_scan_set(cfg: ScanDataConfig, seed: int, cache_dir: Path, mesh_dir: Path | None = None,
                           progress: bool = False) -> ScanPatchSet:
    """The set from ``cache_dir`` if built before with the same settings, else build and cache it."""
    names = [] if mesh_dir is None else [p.name for p in read_mesh_split(mesh_dir, held_out_fraction=cfg.held_out_fraction).train]
    return load_or_build_set(cache_path(cfg, seed, cache_dir, names), lambda: build_scan_set(cfg, seed, mesh_dir, progress))
