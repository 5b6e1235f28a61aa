"""Tests for graphite_bench.protocols (uses ../shared/data)."""

import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from graphite_bench.metrics import inlier_ratio
from graphite_bench.protocols import (
    ObjectPair,
    crop_by_plane,
    dcp_pose,
    iter_object_pairs,
    load_3dmatch_pair,
    make_object_pair,
)
from graphite_train.meshes import load_unit_mesh

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
MESH_DIR = DATA / "meshes"
PAIR_DIR = DATA / "scans" / "3dmatch_pair"



@pytest.fixture(scope="module")
def duck(mesh_files):
    return load_unit_mesh(MESH_DIR / "duck.ply")


def _apply(T, pts):
    return pts @ T[:3, :3].T + T[:3, 3]


def _chamfer(a, b):
    return 0.5 * (cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean())


# --------------------------------------------------------------------------- poses
def test_dcp_pose_angles_in_range_and_rotation_orthonormal():
    rng = np.random.default_rng(123)
    for _ in range(200):
        T, euler = dcp_pose(rng)
        assert T.shape == (4, 4) and euler.shape == (3,)
        assert np.all(euler >= 0.0) and np.all(euler <= 45.0)
        R, t = T[:3, :3], T[:3, 3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
        assert np.all(np.abs(t) <= 0.5)
        np.testing.assert_array_equal(T[3], [0, 0, 0, 1])
        # DCP convention: R = Rx Ry Rz == from_euler('zyx', [z, y, x]); euler is (z, y, x)
        z, y, x = euler
        Rx = Rotation.from_euler("x", x, degrees=True).as_matrix()
        Ry = Rotation.from_euler("y", y, degrees=True).as_matrix()
        Rz = Rotation.from_euler("z", z, degrees=True).as_matrix()
        np.testing.assert_allclose(R, Rx @ Ry @ Rz, atol=1e-12)
        np.testing.assert_allclose(Rotation.from_matrix(R).as_euler("zyx", degrees=True), euler, atol=1e-9)


def test_dcp_pose_bounds_and_determinism():
    T0, e0 = dcp_pose(7, max_angle_deg=10.0, max_translation=0.1)
    T1, e1 = dcp_pose(np.random.default_rng(7), max_angle_deg=10.0, max_translation=0.1)
    np.testing.assert_array_equal(T0, T1)
    np.testing.assert_array_equal(e0, e1)
    assert np.all(e0 <= 10.0) and np.all(np.abs(T0[:3, 3]) <= 0.1)
    T_id, e_id = dcp_pose(0, max_angle_deg=0.0, max_translation=0.0)
    np.testing.assert_allclose(T_id, np.eye(4))
    with pytest.raises(ValueError):
        dcp_pose(0, max_angle_deg=-1.0)


# --------------------------------------------------------------------------- pairs
def test_exact_pair_without_noise_or_resampling(duck):
    pair = make_object_pair(duck, np.random.default_rng(0), num_points=1024, resample_target=False)
    assert isinstance(pair, ObjectPair)
    assert pair.source.shape == (1024, 3) and pair.target.shape == (1024, 3)
    moved = _apply(pair.T_gt, pair.source)
    dist, idx = cKDTree(pair.target).query(moved)
    assert dist.max() < 1e-9
    assert len(np.unique(idx)) == 1024  # a bijection: target is a permutation of T(source)
    assert not np.allclose(moved, pair.target)  # ... and it is actually permuted
    np.testing.assert_array_equal(pair.R_gt, pair.T_gt[:3, :3])
    np.testing.assert_array_equal(pair.t_gt, pair.T_gt[:3, 3])
    assert inlier_ratio(pair.source, pair.target[idx], pair.T_gt, tau1=1e-6) == 1.0


def test_resampled_pair_differs_but_chamfer_small(duck):
    pair = make_object_pair(duck, 1, num_points=1024)
    moved = _apply(pair.T_gt, pair.source)
    dist, _ = cKDTree(pair.target).query(moved)
    assert np.median(dist) > 1e-4  # independent samples: no exact correspondences
    aligned = _chamfer(moved, pair.target)
    assert aligned < 0.08  # unit-sphere object, ~1024 points
    assert _chamfer(pair.source, pair.target) > 3 * aligned  # the pose matters


def test_target_only_noise_is_clipped(duck):
    clip = 0.02
    pair = make_object_pair(duck, 2, noise_sigma=0.01, noise_clip=clip, resample_target=False)
    moved = _apply(pair.T_gt, pair.source)
    dist, _ = cKDTree(pair.target).query(moved)
    assert dist.max() <= np.sqrt(3) * clip + 1e-12
    assert np.median(dist) > 1e-3  # the target is noisy, the source is not
    # the source stays on the surface
    _, d_surf, _ = trimesh.proximity.closest_point(duck, pair.source[:200])
    assert d_surf.max() < 1e-6


def test_pairs_are_deterministic(duck, mesh_files):
    a = make_object_pair(duck, 5, noise_sigma=0.01, crop_ratio=0.7)
    b = make_object_pair(duck, np.random.default_rng(5), noise_sigma=0.01, crop_ratio=0.7)
    c = make_object_pair(duck, 6, noise_sigma=0.01, crop_ratio=0.7)
    for field in ("source", "target", "T_gt", "euler_deg"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    assert not np.allclose(a.T_gt, c.T_gt)

    paths = mesh_files[:3]
    run1 = list(iter_object_pairs(paths, seed=0, pairs_per_mesh=2, num_points=256))
    run2 = list(iter_object_pairs(paths, seed=0, pairs_per_mesh=2, num_points=256))
    assert [n for n, _ in run1] == [p.stem for p in paths for _ in range(2)]
    for (n1, p1), (n2, p2) in zip(run1, run2):
        assert n1 == n2
        np.testing.assert_array_equal(p1.source, p2.source)
        np.testing.assert_array_equal(p1.target, p2.target)
        np.testing.assert_array_equal(p1.T_gt, p2.T_gt)
    # pairs of one mesh do not depend on the order or presence of other meshes
    rev = list(iter_object_pairs(paths[::-1][:1], seed=0, pairs_per_mesh=2, num_points=256))
    np.testing.assert_array_equal(rev[0][1].target, run1[4][1].target)
    # pairs within a mesh and across seeds differ
    assert not np.allclose(run1[0][1].T_gt, run1[1][1].T_gt)
    other = next(iter_object_pairs(paths[:1], seed=1, pairs_per_mesh=1, num_points=256))
    assert not np.allclose(other[1].T_gt, run1[0][1].T_gt)


def test_crop_by_plane_keeps_fraction():
    pts = np.random.default_rng(0).normal(size=(1000, 3))
    kept = crop_by_plane(pts, 0, 0.7)
    assert kept.shape == (700, 3)
    # kept points are a subset lying on one side of a plane: a linear separator exists,
    # recover it as the direction that ranks them first
    rng = np.random.default_rng(0)
    normal = rng.normal(size=3)
    normal /= np.linalg.norm(normal)
    signed = (pts - pts.mean(0)) @ normal
    np.testing.assert_array_equal(kept, pts[np.sort(np.argsort(-signed, kind="stable")[:700])])
    with pytest.raises(ValueError):
        crop_by_plane(pts, 0, 0.0)


def test_crop_pair_keeps_about_70_percent(duck):
    pair = make_object_pair(duck, 3, num_points=1024, resample_target=False, crop_ratio=0.7)
    assert pair.source.shape == (1024, 3) and pair.target.shape == (1024, 3)
    moved = _apply(pair.T_gt, pair.source)
    overlap = np.mean(cKDTree(pair.target).query(moved)[0] < 1e-9)
    # two 70 % crops of the same base sample share at least 40 % of it, i.e. >= 4/7 of each crop
    assert 0.4 / 0.7 - 1e-3 <= overlap < 1.0
    # the crop removes a cap: the source no longer covers the whole surface
    full = make_object_pair(duck, 3, num_points=1024, resample_target=False)
    dense, _ = trimesh.sample.sample_surface(duck, 4000, seed=0)
    spacing = np.median(cKDTree(full.source).query(dense)[0])
    covered = np.mean(cKDTree(pair.source).query(dense)[0] < 3 * spacing)
    assert 0.6 < covered < 0.85
    rpm = make_object_pair(duck, 3, num_points=1024, crop_ratio=0.7, keep_num_points=False)
    assert rpm.source.shape == (717, 3) and rpm.target.shape == (717, 3)


def test_make_object_pair_rejects_bad_arguments(duck):
    with pytest.raises(ValueError):
        make_object_pair(duck, 0, num_points=0)
    with pytest.raises(ValueError):
        make_object_pair(duck, 0, crop_ratio=1.5)
    with pytest.raises(ValueError):
        make_object_pair(duck, 0, noise_sigma=-1)


# --------------------------------------------------------------------------- 3DMatch
def test_load_3dmatch_pair():
    if not PAIR_DIR.is_dir():
        pytest.fail(f"shared 3DMatch pair missing: expected {PAIR_DIR}")
    src, ref, T = load_3dmatch_pair(PAIR_DIR)
    assert src.ndim == 2 and src.shape[1] == 3 and ref.shape[1] == 3
    assert T.shape == (4, 4) and src.dtype == np.float64
    # the demo gt is orthonormal only to ~1e-4 (stored at reduced precision)
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-3)
    # gt maps src into ref's frame: ~45 % overlap within 5 cm after applying it
    d_gt = cKDTree(ref).query(_apply(T, src))[0]
    d_id = cKDTree(ref).query(src)[0]
    assert np.mean(d_gt < 0.05) > 0.3
    assert np.mean(d_gt < 0.05) > 2 * np.mean(d_id < 0.05)


def test_load_3dmatch_pair_names_missing_file(tmp_path):
    for name in ("src.npy", "gt.npy"):
        shutil.copy(PAIR_DIR / name, tmp_path / name)
    with pytest.raises(FileNotFoundError, match="ref.npy"):
        load_3dmatch_pair(tmp_path)
    np.save(tmp_path / "ref.npy", np.zeros((5, 2)))
    with pytest.raises(ValueError):
        load_3dmatch_pair(tmp_path)
