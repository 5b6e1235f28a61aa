"""Stage-2 data: shapes moved by random 6D poses, resampled with noise, and matched patches.

Each pair goes through the inference preprocessing of ``register`` (voxel size from the point
spacing, voxel downsampling, normal estimation), so stage 2 trains on what the network meets.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from graphite_bench.protocols import load_unit_mesh
from graphite_features.config import RegistrationConfig
from graphite_features.io.conversion import PointSet
from graphite_features.patches import farthest_point_seeds
from graphite_features.registration import downsample_with_normals, estimate_voxel_size

from .patch_data import PatchArrays, cut_patches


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
    P = downsample_with_normals(PointSet(p_pts), voxel, cfg)
    Q = downsample_with_normals(PointSet(q_pts), voxel, cfg)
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
