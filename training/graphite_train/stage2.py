"""Stage 2: shapes moved by random 6D poses, resampled with noise, matched patches, and their loss.

Each pair goes through the inference preprocessing of ``register`` (voxel size from the point
spacing, voxel downsampling, normal estimation), so stage 2 trains on what the network meets.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation
from tqdm.auto import tqdm

from graphite_features.config import RegistrationConfig
from graphite_features.errors import InvalidArgumentError
from graphite_features.network import GraphiteNet
from graphite_features.patches import farthest_point_seeds
from graphite_features.pipeline import prepare_cloud
from graphite_features.registration import estimate_voxel_size

from .batches import pad, to_device, trim
from .losses import descriptor_triplet, value_triplet
from .meshes import load_unit_mesh, read_mesh_split
from .patch_data import PatchArrays, cut_patches
from .stage1 import CornerStage

#: Seeds closer than this (patch-radius units) in the same pair overlap: never each other's negatives.
OVERLAP_RADII = 1.5


def procedural_shape(rng: np.random.Generator) -> trimesh.Trimesh:
    """A union (concatenation) of 1-4 random primitives, scaled to fit the unit sphere."""
    parts = []
    for _ in range(int(rng.integers(1, 5))):
        kind = rng.choice(["box", "cylinder", "capsule", "cone", "sphere", "torus"])
        s = rng.uniform(0.3, 1.0, 3)
        if kind == "box":
            m = trimesh.creation.box(extents=s)
        elif kind == "cylinder":
            m = trimesh.creation.cylinder(radius=s[0] / 2, height=s[1], sections=int(rng.integers(6, 33)))
        elif kind == "capsule":
            m = trimesh.creation.capsule(height=s[1], radius=s[0] / 3)
        elif kind == "cone":
            m = trimesh.creation.cone(radius=s[0] / 2, height=s[1], sections=int(rng.integers(3, 33)))
        elif kind == "sphere":
            m = trimesh.creation.icosphere(subdivisions=int(rng.integers(1, 4)), radius=s[0] / 2)
        else:
            m = trimesh.creation.torus(major_radius=s[0] / 2, minor_radius=s[0] / 6)
        T = np.eye(4)
        T[:3, :3] = Rotation.random(random_state=int(rng.integers(2**31))).as_matrix()
        T[:3, 3] = rng.uniform(-0.4, 0.4, 3)
        parts.append(m.apply_transform(T))
    mesh = trimesh.util.concatenate(parts)
    mesh.apply_translation(-mesh.bounds.mean(axis=0))
    mesh.apply_scale(1.0 / np.linalg.norm(mesh.vertices, axis=1).max())
    return mesh


def training_shapes(mesh_paths: list[Path], num_procedural: int, seed: int) -> list[trimesh.Trimesh]:
    """Unit-normalised meshes from files plus ``num_procedural`` procedural shapes."""
    rng = np.random.default_rng(seed)
    shapes = [load_unit_mesh(p) for p in mesh_paths]
    shapes += [procedural_shape(rng) for _ in range(num_procedural)]
    return shapes


@dataclass
class PosePairPatches:
    """Matched patches of one pose pair (S patches each side).

    Attributes:
        anchor / positive: patches of P and of Q.
        anchor_xyz: (S, Pa, 3) float32 anchor members mapped into Q's frame by the true pose,
            relative to the positive's seed, in units of the patch radius.
        positive_xyz: (S, Pb, 3) float32 positive members relative to their seed, same units.
        positive_frames: (S, 3, 3) float32 LRFs of the positive patches (rows: world axes).
        seeds_q: (S, 3) float64 positive seeds in Q's frame, in units of the patch radius.
    """

    anchor: PatchArrays
    positive: PatchArrays
    anchor_xyz: np.ndarray
    positive_xyz: np.ndarray
    positive_frames: np.ndarray
    seeds_q: np.ndarray


def random_pose(rng: np.random.Generator, max_translation: float = 0.5) -> np.ndarray:
    """Uniform random rotation and a translation in [-max_translation, max_translation]^3, as (4, 4)."""
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=int(rng.integers(2**31))).as_matrix()
    T[:3, 3] = rng.uniform(-max_translation, max_translation, 3)
    return T


def make_pose_pair(mesh: trimesh.Trimesh, rng: np.random.Generator, *, num_points: tuple[int, int] = (1024, 2048),
                   noise_max: float = 0.01, num_seeds: int = 24, patch_size: int = 225,
                   radius_voxels: tuple[float, float] = (5.0, 10.0),
                   config: RegistrationConfig | None = None) -> PosePairPatches | None:
    """Sample P, resample and move Q, preprocess both as ``register`` does, and match patches.

    The patch radius is drawn in ``radius_voxels`` (voxels of the estimated voxel size).
    A seed of P is matched to the Q point nearest its true image; seeds whose image has no Q
    point within one voxel are dropped. Returns None when fewer than 4 seeds survive.
    """
    cfg = config or RegistrationConfig()
    n = int(rng.integers(num_points[0], num_points[1] + 1))
    p_pts = trimesh.sample.sample_surface(mesh, n, seed=int(rng.integers(2**31)))[0]
    q_pts = trimesh.sample.sample_surface(mesh, n, seed=int(rng.integers(2**31)))[0]
    sigma = rng.uniform(0.0, noise_max)
    q_pts = q_pts + np.clip(rng.normal(0, sigma, q_pts.shape), -5 * sigma - 1e-12, 5 * sigma + 1e-12)
    T = random_pose(rng)
    q_pts = q_pts @ T[:3, :3].T + T[:3, 3]
    voxel = estimate_voxel_size(p_pts)
    try:
        P, Q = prepare_cloud(p_pts, voxel, config=cfg), prepare_cloud(q_pts, voxel, config=cfg)
    except InvalidArgumentError:  # fewer than 16 points left
        return None
    if len(P) < 32 or len(Q) < 32:
        return None
    radius = rng.uniform(*radius_voxels) * voxel
    seeds_p = farthest_point_seeds(P.points, min(num_seeds, len(P)), start=int(rng.integers(len(P))))
    warped = P.points[seeds_p] @ T[:3, :3].T + T[:3, 3]
    q_tree = cKDTree(Q.points)
    dist, seeds_q = q_tree.query(warped)
    keep = dist < voxel
    if keep.sum() < 4:
        return None
    seeds_p, seeds_q = seeds_p[keep], np.asarray(seeds_q)[keep]
    anchor = cut_patches(P.points, P.normals, seeds_p, radius, patch_size)
    positive = cut_patches(Q.points, Q.normals, seeds_q, radius, patch_size, tree=q_tree)
    centre_q = Q.points[seeds_q][:, None, :]
    anchor_xyz = ((P.points[anchor.index] @ T[:3, :3].T + T[:3, 3]) - centre_q) / radius
    positive_xyz = (Q.points[positive.index] - centre_q) / radius
    return PosePairPatches(anchor=anchor, positive=positive, anchor_xyz=anchor_xyz.astype(np.float32),
                           positive_xyz=positive_xyz.astype(np.float32),
                           positive_frames=positive.frames.astype(np.float32), seeds_q=Q.points[seeds_q] / radius)


@dataclass
class PosePairSet:
    """All matched patches of the stage-2 pose pairs (M patch pairs, padded to P).

    Attributes:
        anchor_feats / pos_feats: (M, P, 6) float32; anchor_mask / pos_mask: (M, P) bool.
        anchor_xyz / pos_xyz: (M, P, 3) float32 members in Q's frame relative to the positive seed,
            patch-radius units (see :class:`PosePairPatches`).
        pos_axis: (M, 3) float32 normal axis (LRF z) of each positive patch.
        seeds_q: (M, 3) positive seeds in Q's frame, patch-radius units. pair_id: (M,) pose pair index.
    """

    anchor_feats: np.ndarray
    anchor_mask: np.ndarray
    anchor_xyz: np.ndarray
    pos_feats: np.ndarray
    pos_mask: np.ndarray
    pos_xyz: np.ndarray
    pos_axis: np.ndarray
    seeds_q: np.ndarray
    pair_id: np.ndarray

    def __len__(self) -> int:
        return len(self.pair_id)


def build_pose_pair_set(mesh_dir: Path, *, num_pairs: int, seed: int, num_seeds: int, num_procedural: int,
                        held_out_fraction: float, patch_size: int,
                        progress: bool = False) -> tuple[PosePairSet, list[str]]:
    """Generate the pose pairs in memory (deterministic from ``seed``); returns them and the held-in mesh names."""
    train_paths = read_mesh_split(mesh_dir, held_out_fraction=held_out_fraction).train
    shapes = training_shapes(train_paths, num_procedural, seed=seed + 17)
    rng = np.random.default_rng(seed + 29)
    pairs: list[PosePairPatches] = []
    with tqdm(total=num_pairs, desc="stage 2 data", disable=not progress, leave=False) as bar:
        while len(pairs) < num_pairs:
            pair = make_pose_pair(shapes[int(rng.integers(len(shapes)))], rng, num_seeds=num_seeds,
                                  patch_size=patch_size)
            if pair is not None:
                pairs.append(pair)
                bar.update(1)

    def cat(get):
        return np.concatenate([pad(get(p), patch_size) for p in pairs])

    data = PosePairSet(
        anchor_feats=cat(lambda p: p.anchor.feats), anchor_mask=cat(lambda p: p.anchor.mask),
        anchor_xyz=cat(lambda p: p.anchor_xyz), pos_feats=cat(lambda p: p.positive.feats),
        pos_mask=cat(lambda p: p.positive.mask), pos_xyz=cat(lambda p: p.positive_xyz),
        pos_axis=np.concatenate([p.positive_frames[:, :, 2] for p in pairs]).astype(np.float32),
        seeds_q=np.concatenate([p.seeds_q for p in pairs]),
        pair_id=np.concatenate([np.full(len(p.seeds_q), i) for i, p in enumerate(pairs)]),
    )
    return data, [p.name for p in train_paths]


def pose_pair_loss(model: GraphiteNet, data: PosePairSet, idx: np.ndarray, device: torch.device | str,
                   margin: float, rng: np.random.Generator) -> tuple[torch.Tensor, dict[str, float]]:
    """L_D + value triplet on patch pairs ``idx``; ``rng`` draws the wrong-alignment angles. Returns (total, parts)."""
    b = len(idx)
    am, af, ax = trim(data.anchor_mask[idx], data.anchor_feats[idx], data.anchor_xyz[idx])
    pm, pf, px = trim(data.pos_mask[idx], data.pos_feats[idx], data.pos_xyz[idx])
    width = max(am.shape[1], pm.shape[1])
    feats = np.concatenate([pad(af, width), pad(pf, width)])
    mask = np.concatenate([pad(am, width), pad(pm, width)])
    feats_t, mask_t = to_device(device, feats, mask)
    out = model.forward_patches(feats_t, mask_t)
    pair = data.pair_id[idx]
    seeds = data.seeds_q[idx]
    close = np.linalg.norm(seeds[:, None] - seeds[None], axis=2) < OVERLAP_RADII
    not_neg = torch.from_numpy((pair[:, None] == pair[None]) & close).to(device)
    l_d = descriptor_triplet(out.descriptors[:b], out.descriptors[b:], not_neg, margin)
    angle = torch.from_numpy(rng.uniform(np.pi / 3, 5 * np.pi / 3, b).astype(np.float32)).to(device)
    ax_t, px_t, am_t, pm_t, axis_t = to_device(device, ax, px, am, pm, data.pos_axis[idx])
    l_v = value_triplet(out.values[:b, : am.shape[1]], out.values[b:, : pm.shape[1]], ax_t, px_t, am_t, pm_t,
                        axis_t, angle, margin)
    return l_d + l_v, {"L_D": l_d.item(), "L_Vt": l_v.item()}


class PosePairStage:
    """Stage 2: descriptor and value triplet losses on matched patches of pose pairs of meshes.

    The score has no stage-2 target; with ``replay`` (the run's corner stage) its score loss on
    ``batch_size // 2`` corner pairs is added with weight ``replay_weight`` to keep it calibrated.

    Args:
        steps: optimiser steps. mesh_dir: folder of training meshes (a held-out share is kept out).
        num_pairs / num_seeds: pose pairs and matched patches per pair. num_procedural: procedural
        shapes added. held_out_fraction: the committed split's share (see graphite_train.meshes.read_mesh_split). batch_size: patch pairs per step.
        margin: triplet margin. patch_size: points per patch.
    """

    name = "pose_pairs"

    def __init__(self, *, steps: int, mesh_dir: Path, num_pairs: int, num_seeds: int, num_procedural: int,
                 held_out_fraction: float, batch_size: int, margin: float = 1.0, patch_size: int = 225,
                 replay: CornerStage | None = None, replay_weight: float = 0.0) -> None:
        self.steps = steps
        self.mesh_dir = Path(mesh_dir)
        self.num_pairs = num_pairs
        self.num_seeds = num_seeds
        self.num_procedural = num_procedural
        self.held_out_fraction = held_out_fraction
        self.batch_size = batch_size
        self.margin = margin
        self.patch_size = patch_size
        self.replay = replay if replay_weight > 0 else None
        self.replay_weight = replay_weight
        self.data: PosePairSet | None = None
        self.metadata: dict = {}

    def prepare(self, seed: int, cache_dir: Path, progress: bool) -> None:
        """Generate the pose pairs (and load the replayed corner set)."""
        if self.replay is not None:
            self.replay.prepare(seed, cache_dir, progress)
        if self.data is None:
            self.data, names = build_pose_pair_set(
                self.mesh_dir, num_pairs=self.num_pairs, seed=seed, num_seeds=self.num_seeds,
                num_procedural=self.num_procedural, held_out_fraction=self.held_out_fraction,
                patch_size=self.patch_size, progress=progress)
            self.metadata = {"training_meshes": names}

    def loss(self, model: GraphiteNet, rng: np.random.Generator, device: torch.device) -> tuple[torch.Tensor, dict[str, float]]:
        idx = rng.choice(len(self.data), size=min(self.batch_size, len(self.data)), replace=False)
        loss, parts = pose_pair_loss(model, self.data, idx, device, self.margin, rng)
        if self.replay is not None:
            l_s = self.replay.score_replay(model, rng, device, self.batch_size // 2)
            loss = loss + self.replay_weight * l_s
            parts["L_S"] = l_s.item()
        return loss, parts
