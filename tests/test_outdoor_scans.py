"""The outdoor generator's scanners: laser patterns, returns and noise, sensor-frame scans, walks, overlapping pairs."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from graphite_features.patches import point_spacing
from graphite_train.outdoor.cast import LaserRenderer
from graphite_train.outdoor.layout import OutdoorScene, make_scene
from graphite_train.outdoor.path import scan_poses, walk
from graphite_train.outdoor.returns import LaserReturns
from graphite_train.outdoor.scanner import SpinningLidar, TiltingScanner, draw_scanner
from graphite_train.outdoor.scans import laser_returns, take_scan, voxel_centroids
from graphite_train.outdoor.terrain import Terrain
from graphite_train.scenes.fragments import relative_pose
from graphite_train.scenes.pairs import overlap_ratio, transform

#: A return model that keeps every hit within range, without noise.
EXACT = LaserReturns(max_range=30.0, random_drop=0.0, sigma_0=0.0, sigma_per_m=0.0, jitter=0.0, reference_reflectivity=1e-3)


def flat_scene(walls: list[tuple[float, float]] = (), half: float = 40.0, reflectivity: float = 0.5) -> OutdoorScene:
    """Flat ground at z = 0 and, for each (x, height) in ``walls``, a wall across x at that distance."""
    ground = Terrain(heights=np.zeros((3, 3)), step=half, half=half).mesh()
    parts = [ground] + [trimesh.creation.box((0.2, 2 * half, h), trimesh.transformations.translation_matrix((x + 0.1, 0, h / 2)))
                        for x, h in walls]
    mesh = trimesh.util.concatenate(parts)
    return OutdoorScene(mesh=mesh, reflectivity=np.full(len(mesh.faces), reflectivity, np.float32),
                        terrain=Terrain(np.zeros((3, 3)), half, half), obstacles=np.zeros((0, 3)), walk_radius=5.0, kind="test")


def level_pose(xyz, yaw: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", yaw).as_matrix()
    T[:3, 3] = xyz
    return T


def test_tilting_scanner_draws_lines_in_tilted_planes():
    scanner = TiltingScanner(tilt_deg=(-20.0, 40.0), tilt_step_deg=2.0)
    d, tilt = scanner.directions(np.random.default_rng(0))
    assert np.allclose(np.linalg.norm(d, axis=1), 1.0)
    lines = np.unique(tilt)
    assert len(lines) == 30 and np.allclose(np.diff(np.degrees(lines)), 2.0)
    assert len(d) == 30 * 1081  # 270 degrees in 0.25 degree steps
    normal = np.stack([-np.sin(tilt), np.zeros_like(tilt), np.cos(tilt)], axis=1)
    assert np.abs((d * normal).sum(axis=1)).max() < 1e-12
    az = np.degrees(np.arctan2(d[:, 1], d[:, 0]))
    assert np.abs(az).max() <= 135.0 + 1e-9  # the back quarter is blind
    # the returns of a scan stay on their planes: noise moves them along the ray, never off it
    scene = flat_scene([(6.0, 5.0)])
    raw = laser_returns(LaserRenderer(scene.mesh), scene, level_pose((0, 0, 0.5)), scanner, LaserReturns(), np.random.default_rng(1))
    n = np.stack([-np.sin(raw.line), np.zeros_like(raw.line), np.cos(raw.line)], axis=1)
    assert len(raw.points) > 10000 and np.abs((raw.points * n).sum(axis=1)).max() < 1e-9


def test_spinning_lidar_draws_rings_on_flat_ground():
    lidar = SpinningLidar(beams=16, elevation_deg=(-15.0, 15.0), step_deg=0.5)
    scene = flat_scene()
    h = 1.8
    raw = laser_returns(LaserRenderer(scene.mesh), scene, level_pose((0, 0, h)), lidar, EXACT, np.random.default_rng(0))
    el = np.arcsin(raw.points[:, 2] / np.linalg.norm(raw.points, axis=1))
    assert np.allclose(el, raw.line, atol=1e-6)  # every return on its beam's cone
    assert len(np.unique(raw.line)) == 6  # the beams 5-15 degrees down reach the ground within 30 m, the rest miss
    radius = np.linalg.norm(raw.points[:, :2], axis=1)
    assert np.allclose(radius, h / np.tan(-raw.line), rtol=1e-4)  # ring k at h / tan(elevation_k)
    # after voxelisation the rings are still there: ground points bunch at the ring radii
    scan = take_scan(LaserRenderer(scene.mesh), scene, level_pose((0, 0, h)), lidar, EXACT, np.random.default_rng(0))
    rings = np.unique(h / np.tan(-raw.line))
    r = np.linalg.norm(scan.points[:, :2], axis=1)
    assert np.abs(r[:, None] - rings[None]).min(axis=1).max() < 0.05


def test_returns_stay_within_the_working_range_in_the_sensor_frame():
    scene = make_scene(np.random.default_rng(2), "yard")
    renderer = LaserRenderer(scene.mesh)
    returns = LaserReturns(min_range=0.6, max_range=12.0)
    pose = scan_poses(scene, np.random.default_rng(3), 1, height=(1.0, 1.0))[0]
    raw = laser_returns(renderer, scene, pose, draw_scanner(np.random.default_rng(4), "tilting"), returns, np.random.default_rng(5))
    r = np.linalg.norm(raw.points, axis=1)
    assert raw.exact_range.min() >= 0.6 and raw.exact_range.max() <= 12.0
    assert np.abs(r - raw.exact_range).max() < 6 * returns.sigma(12.0)
    # the sensor is at the origin of the points' frame: mapped by the pose, they land on the scene's surfaces
    d = renderer.distance(transform(pose, raw.points))
    assert np.median(d) < 2 * returns.sigma(np.median(r)) and np.quantile(d, 0.99) < 5 * returns.sigma(12.0)


def test_range_noise_grows_with_range_as_specified():
    returns = LaserReturns(random_drop=0.0, jitter=0.0)
    lidar = SpinningLidar(beams=8, elevation_deg=(2.0, 9.0), step_deg=0.5)  # up from the ground: the wall alone
    for x in (3.0, 12.0):
        scene = flat_scene([(x, 30.0)], reflectivity=0.9)
        raw = laser_returns(LaserRenderer(scene.mesh), scene, level_pose((0, 0, 0.3)), lidar, returns, np.random.default_rng(0))
        ahead = np.abs(raw.points[:, 1]) < 0.5 * x  # rays within about 25 degrees of the wall's normal
        err = np.linalg.norm(raw.points[ahead], axis=1) - raw.exact_range[ahead]
        assert len(err) > 300 and err.std() == pytest.approx(returns.sigma(raw.exact_range[ahead]).mean(), rel=0.12)
    assert returns.sigma(20.0) == pytest.approx(0.025) and returns.sigma(1.0) < 0.007


def test_dark_and_grazing_returns_are_lost():
    returns = LaserReturns(max_range=25.0, random_drop=0.0)
    rng = np.random.default_rng(0)
    n = 20000
    rate = lambda r, cos, rho: returns.detected(np.full(n, r), np.full(n, cos), np.full(n, rho), rng).mean()  # noqa: E731
    assert rate(8.0, 1.0, 0.5) == 1.0
    assert rate(8.0, 1.0, 0.03) < 0.05  # glass
    assert rate(30.0, 1.0, 0.9) == 0.0  # beyond the reach
    assert rate(0.3, 1.0, 0.9) == 0.0  # inside the mount's shadow
    by_angle = [rate(15.0, np.cos(np.radians(a)), 0.5) for a in (0, 60, 80, 88)]
    assert by_angle[0] > 0.9 and all(a > b for a, b in zip(by_angle, by_angle[1:])) and by_angle[-1] < 0.02
    by_range = [rate(r, 0.7, 0.5) for r in (10.0, 15.0, 18.0, 21.0)]
    assert by_range[0] > 0.99 and all(a > b for a, b in zip(by_range, by_range[1:])) and by_range[-1] < 0.1


def test_point_density_falls_with_range():
    scene = flat_scene()
    scan = take_scan(LaserRenderer(scene.mesh), scene, level_pose((0, 0, 1.5)), TiltingScanner(tilt_deg=(-40.0, 0.0), tilt_step_deg=0.5),
                     EXACT, np.random.default_rng(0))
    r = np.linalg.norm(scan.points[:, :2], axis=1)
    near, far = scan.points[(r > 2) & (r < 4)], scan.points[(r > 10) & (r < 14)]
    assert 0.035 < point_spacing(near) < 0.055  # every voxel filled near the sensor (centroids sit a little closer than a grid)
    assert point_spacing(far) > 2 * point_spacing(near)
    assert len(far) / (np.pi * (14 ** 2 - 10 ** 2)) < 0.3 * len(near) / (np.pi * (4 ** 2 - 2 ** 2))


def test_voxel_centroids():
    pts = np.array([[0.01, 0.01, 0.01], [0.03, 0.03, 0.03], [0.12, 0.0, 0.0], [-0.01, 0.0, 0.0]])
    c = voxel_centroids(pts, 0.05)
    assert np.allclose(c, [[-0.01, 0, 0], [0.02, 0.02, 0.02], [0.12, 0, 0]])


def test_walk_keeps_clear_of_obstacles_and_inside_the_area():
    scene = make_scene(np.random.default_rng(6), "forest")
    rng = np.random.default_rng(7)
    xy = walk(scene, rng, 30, step=(0.5, 2.0))
    # every position is a step from an earlier one (the last, or where a boxed-in walk branches), none twice
    apart = np.linalg.norm(xy[:, None] - xy[None], axis=2)
    assert all(np.any((apart[k, :k] >= 0.5 - 1e-9) & (apart[k, :k] <= 2.0 + 1e-9)) for k in range(1, 30))
    assert apart[np.triu_indices(30, 1)].min() > 0
    assert np.mean(np.diag(apart, 1) <= 2.0 + 1e-9) > 0.8  # mostly a walk, not jumps
    assert np.linalg.norm(xy, axis=1).max() <= scene.walk_radius
    gap = np.linalg.norm(xy[:, None] - scene.obstacles[None, :, :2], axis=2) - scene.obstacles[None, :, 2]
    assert gap.min() > 0.3
    poses = scan_poses(scene, rng, 10, height=(0.4, 0.5), level_deg=1.0)
    above = poses[:, 2, 3] - scene.terrain.height_at(poses[:, :2, 3])
    assert np.all((above > 0.25) & (above < 0.65))
    assert np.allclose(np.einsum("kij,kil->kjl", poses[:, :3, :3], poses[:, :3, :3]), np.eye(3))
    assert np.degrees(np.arccos(poses[:, 2, 2])).max() < 6  # levelled by eye


@pytest.fixture(scope="module")
def park_pair():
    scene = make_scene(np.random.default_rng(11), "park")
    renderer = LaserRenderer(scene.mesh)
    rng = np.random.default_rng(12)
    poses = scan_poses(scene, rng, 2, height=(0.3, 0.3), step=(1.0, 1.0))
    scanner, returns = draw_scanner(rng, "tilting"), LaserReturns(max_range=20.0)
    return scene, renderer, [take_scan(renderer, scene, P, scanner, returns, rng) for P in poses]


def test_scans_one_metre_apart_overlap_and_their_true_pose_aligns_them(park_pair):
    scene, renderer, (ref, src) = park_pair
    assert np.linalg.norm(ref.pose[:3, 3] - src.pose[:3, 3]) == pytest.approx(1.0, abs=0.1)
    for s in (ref, src):
        assert 20000 < len(s.points) < 120000 and np.linalg.norm(s.points, axis=1).min() > 0.5
        assert np.allclose(np.linalg.norm(s.normals, axis=1), 1.0)
    T = relative_pose(ref, src)
    r = overlap_ratio(ref, src, T, radius=0.075)
    assert 0.3 < r < 0.95
    # under the true pose, src's points lie on ref's surfaces: within a voxel or two of ref's points and of the scene
    d, _ = cKDTree(ref.points).query(transform(T, src.points), distance_upper_bound=0.5)
    d = d[np.isfinite(d)]
    assert np.median(d) < 0.04 and np.quantile(d[d < 0.1], 0.9) < 0.07
    on_mesh = renderer.distance(transform(src.pose, src.points))
    assert np.median(on_mesh) < 0.015 and np.quantile(on_mesh, 0.9) < 0.05
    wrong = T @ level_pose((0.0, 0.0, 0.0), np.radians(5.0))
    assert overlap_ratio(ref, src, wrong, radius=0.075) < 0.7 * r
