"""Tests for the stage-1 synthetic corner generator (graphite_train.corners)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from graphite_train import corners as C
from graphite_train.stage1 import corner_patches

VOXEL = 0.05


def _hand_box_corner(apex=(0.0, 0.0, 0.0), size=1.0) -> trimesh.Trimesh:
    """Three unit squares x=0, y=0, z=0 of the cube [-1,0]^3, shifted to `apex`."""
    s = -size
    v = np.array([[0, 0, 0], [s, 0, 0], [0, s, 0], [0, 0, s],
                  [0, s, s], [s, 0, s], [s, s, 0]], dtype=float) + np.asarray(apex)
    f = np.array([[0, 2, 4], [0, 4, 3], [0, 3, 5], [0, 5, 1], [0, 1, 6], [0, 6, 2]])
    return trimesh.Trimesh(v, f, process=False)


def _hand_plane(z=0.0, half=1.0, n=6) -> trimesh.Trimesh:
    """Planar square grid (interior vertices, so the deficit is measured) at height z."""
    xs = np.linspace(-half, half, n + 1)
    xx, yy = np.meshgrid(xs, xs)
    v = np.stack([xx.ravel(), yy.ravel(), np.full(xx.size, z)], axis=1)
    idx = np.arange(v.shape[0]).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    f = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3),
                        np.stack([a, d, c], -1).reshape(-1, 3)])
    return trimesh.Trimesh(v, f, process=False)


def _apex_face_planes(corner: C.Corner) -> int:
    """Number of distinct face planes among the triangles touching the apex vertex."""
    vid = int(np.argmin(np.linalg.norm(corner.mesh.vertices - corner.apex, axis=1)))
    touching = np.any(corner.mesh.faces == vid, axis=1)
    normals = corner.mesh.face_normals[touching]
    distinct = []
    for n in normals:
        if not any(np.dot(n, m) > 1 - 1e-9 for m in distinct):
            distinct.append(n)
    return len(distinct)


# ------------------------------------------------------------------ labels / scores


def test_hand_made_box_corner_score_and_labels():
    apex = np.array([0.3, -0.2, 0.5])
    box = C.corner_score(_hand_box_corner(apex), apex)
    flat = C.corner_score(_hand_plane(), np.zeros(3))
    assert flat == pytest.approx(0.0, abs=1e-9)
    # deficit of a cube corner is pi/2 -> S = 1 - exp(-pi/2)
    assert box == pytest.approx(1 - np.exp(-np.pi / 2), abs=1e-9)
    assert box > flat + 0.5

    corner = C.box_corner((0.8, 1.1, 1.3))
    assert corner.num_faces == 3 and corner.kind == "box"
    np.testing.assert_array_equal(corner.apex, np.zeros(3))
    assert _apex_face_planes(corner) == 3
    # convex: the apex is the extreme point of the mesh along the visible axis
    assert np.max(corner.mesh.vertices @ corner.axis) <= 1e-12
    assert corner.score == pytest.approx(box)


def test_flat_and_gently_curved_patches_score_near_zero():
    assert C.flat_patch().score == pytest.approx(0.0, abs=1e-9)
    assert C.flat_patch((0.15, 0.12)).score < 0.01
    rng = np.random.default_rng(0)
    for _ in range(10):
        c = C.make_corner(rng, "flat")
        assert c.kind == "flat" and 0.0 <= c.score < 0.01


def test_score_grows_with_sharpness():
    slopes = [0.3, 0.7, 1.5, 3.0]
    scores = [C.cone_corner(s).score for s in slopes]
    assert all(a < b for a, b in zip(scores, scores[1:]))
    # analytic deficit of a circular cone: 2 pi (1 - sin(half angle)), tan(half angle) = 1/s
    s = 1.0
    deficit = 2 * np.pi * (1 - 1 / np.sqrt(1 + s * s))
    assert C.cone_corner(s).score == pytest.approx(1 - np.exp(-deficit), abs=1e-3)  # 64 facets
    assert C.cone_corner(s, rounding=0.15).score < C.cone_corner(s).score - 0.1


@pytest.mark.parametrize("k", range(3, 11))
def test_pyramid_with_k_faces_reports_k(k):
    thetas = 2 * np.pi * np.arange(k) / k + 0.1
    corner = C.pyramid_corner(thetas, np.linspace(0.8, 1.6, k))
    assert corner.num_faces == k
    assert _apex_face_planes(corner) == k


def test_random_corners_are_consistent():
    rng = np.random.default_rng(42)
    seen = set()
    for _ in range(60):
        c = C.make_corner(rng)
        seen.add(c.kind)
        assert isinstance(c.mesh, trimesh.Trimesh)
        assert c.apex.shape == (3,) and c.apex.dtype == np.float64
        assert 0.0 <= c.score <= 1.0
        assert np.linalg.norm(c.mesh.vertices, axis=1).max() < 2.0  # about unit size
        assert np.min(np.linalg.norm(c.mesh.vertices - c.apex, axis=1)) < 1e-12
        if c.kind in ("pyramid", "box", "box_inner", "prism"):
            assert _apex_face_planes(c) == c.num_faces
            assert 3 <= c.num_faces <= 10
        vid = int(np.argmin(np.linalg.norm(c.mesh.vertices - c.apex, axis=1)))
        touching = np.any(c.mesh.faces == vid, axis=1)
        assert np.all(c.mesh.face_normals[touching] @ c.axis > 0)
    assert seen == set(C.CORNER_KINDS)
    counts = [C.make_corner(np.random.default_rng(i), "pyramid").num_faces for i in range(120)]
    assert set(counts) == set(range(3, 11))


# ------------------------------------------------------------------ renderer


def test_depth_at_centre_equals_distance_to_box_face():
    W = H = 65  # odd: the centre pixel is exactly the principal point
    K = C.make_intrinsics(W, H, 60.0)
    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    box.apply_translation([0.4, -1.0, 2.0])
    # camera on the +x side of the box, looking at it along -x, at distance 2.3 from the face
    eye = np.array([0.4 + 0.5 + 2.3, -1.0, 2.0])
    cam = C.look_at(eye, [0.4, -1.0, 2.0], roll=0.7)
    depth = C.render_depth(box, cam, K, W, H)
    assert depth.shape == (H, W) and depth.dtype == np.float64
    assert depth[32, 32] == pytest.approx(2.3, abs=1e-9)
    assert np.isinf(depth[0, 0])  # the box does not fill the image corners


def test_depth_matches_analytic_tilted_plane():
    W, H = 48, 40
    K = C.make_intrinsics(W, H, 70.0)
    n = np.array([0.3, -0.2, 1.0])
    n /= np.linalg.norm(n)
    d = 2.0
    # big quad on the plane n.x = d (camera frame = world frame)
    e1 = np.cross(n, [1.0, 0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    c = n * d
    quad = np.array([c + 10 * (a * e1 + b * e2) for a, b in [(-1, -1), (1, -1), (1, 1), (-1, 1)]])
    mesh = trimesh.Trimesh(quad, [[0, 1, 2], [0, 2, 3]], process=False)
    depth = C.render_depth(mesh, np.eye(4), K, W, H)
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)
    np.testing.assert_allclose(depth, d / (rays @ n), rtol=1e-10)
    pts = C.backproject(depth, np.eye(4), K)
    assert pts.shape == (W * H, 3)
    np.testing.assert_allclose(pts @ n, d, atol=1e-9)


def test_zbuffer_picks_nearest_of_stacked_planes():
    W = H = 32
    K = C.make_intrinsics(W, H, 60.0)
    far = _hand_plane(z=0.0, half=5.0, n=2)
    near = _hand_plane(z=1.0, half=0.3, n=2)
    # far plane listed first, so the nearest must win regardless of triangle order
    mesh = trimesh.util.concatenate([far, near])
    cam = C.look_at([0.0, 0.0, 3.0], [0.0, 0.0, 0.0])
    depth, face = C.render_depth_and_faces(mesh, cam, K, W, H)
    centre = depth[H // 2 - 2:H // 2 + 2, W // 2 - 2:W // 2 + 2]
    np.testing.assert_allclose(centre, 2.0, atol=1e-9)
    assert np.all(face[H // 2 - 2:H // 2 + 2, W // 2 - 2:W // 2 + 2] >= len(far.faces))
    np.testing.assert_allclose(depth[0, :], 3.0, atol=1e-9)  # outside the near square
    assert set(np.unique(np.round(depth, 9))) == {2.0, 3.0}


def _corner_cameras(rng, kind):
    """A corner of ``kind`` and cameras looking at it: far, near (mesh partly behind the camera), oblique."""
    corner = C.make_corner(rng, kind)
    cams = []
    for distance, spread in ((2.0, 0.05), (0.4, 0.05), (2.5, 0.6)):
        eye = corner.apex + distance * corner.axis + rng.normal(0, spread, 3)
        cams.append(C.look_at(eye, corner.apex + rng.normal(0, 0.05, 3), roll=rng.uniform(0, 6)))
    return corner, cams


@pytest.mark.parametrize("kind", sorted(C.CORNER_KINDS))
def test_renderer_matches_trimesh_nearest_hit(kind):
    """Same pixels hit and the same z-depth as trimesh's exact ray casting, on every kind of corner."""
    rng = np.random.default_rng(sorted(C.CORNER_KINDS).index(kind))
    W = H = 40
    K = C.make_intrinsics(W, H, 60.0)
    corner, cams = _corner_cameras(rng, kind)
    for cam in cams:
        depth, face = C.render_depth_and_faces(corner.mesh, cam, K, W, H)
        depth, face = depth.ravel(), face.ravel()
        rays = C.pixel_rays(K, W, H) @ cam[:3, :3].T
        origins = np.repeat(cam[None, :3, 3], len(rays), axis=0)
        tri_id, ray_id, loc = corner.mesh.ray.intersects_id(origins, rays, multiple_hits=False,
                                                            return_locations=True)
        ref = np.full(W * H, np.inf)
        ref_face = np.full(W * H, -1)
        if len(ray_id):
            ref[ray_id] = (np.reshape(loc, (-1, 3)) - cam[:3, 3]) @ cam[:3, 2]
            ref_face[ray_id] = tri_id
        hit_ref, hit = np.isfinite(ref), np.isfinite(depth)
        assert np.sum(hit_ref != hit) <= 2  # rays through exact silhouette edges may differ
        assert np.array_equal(hit, face >= 0)
        both = hit_ref & hit
        assert both.sum() > 20
        np.testing.assert_allclose(depth[both], ref[both], rtol=0, atol=1e-9)
        assert np.mean(face[both] == ref_face[both]) > 0.98  # rays through shared edges may pick either side


def test_voxel_subsample_one_real_point_per_voxel():
    rng = np.random.default_rng(3)
    pts = rng.uniform(0, 1, (3000, 3))
    idx = C.voxel_subsample(pts, 0.25)
    keys = np.floor(pts[idx] / 0.25).astype(int)
    assert len(np.unique(keys, axis=0)) == len(idx) == 64


def test_voxel_subsample_breaks_ties_by_index_not_by_rounding():
    pts = np.array([[0.01, 0.01, 0.01], [0.03, 0.01, 0.01]])  # one voxel: both equally far from the centroid
    for eps in (0.0, 1e-15, -1e-15):
        assert C.voxel_subsample(pts + [[0, 0, 0], [eps, 0, 0]], 0.25).tolist() == [0]
    assert C.voxel_subsample(pts[::-1], 0.25).tolist() == [0]


# ------------------------------------------------------------------ camera pairs


def test_views_overlap_and_contain_the_apex():
    rng = np.random.default_rng(7)
    for kind in ("box", "pyramid", "cone", "prism", "box_inner"):
        corner = C.make_corner(rng, kind)
        views = C.render_corner_pair(corner, rng, VOXEL, cone_half_angle_deg=12.0,
                                     distance_range=(2.0, 2.3))
        for pts, nrm, cam, ia in ((views.points1, views.normals1, views.cam1, views.apex_index1),
                                  (views.points2, views.normals2, views.cam2, views.apex_index2)):
            assert pts.ndim == 2 and pts.shape[1] == 3 and pts.dtype == np.float64
            assert nrm.shape == pts.shape
            assert len(pts) > 200
            dist = np.linalg.norm(pts - corner.apex, axis=1)
            assert dist[ia] == dist.min() <= np.sqrt(3) * VOXEL
            np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-9)
            assert np.all(np.sum(nrm * (cam[:3, 3] - pts), axis=1) > 0)  # towards the camera
            # voxel subsampled: no two points closer than... at most one per voxel-ish
            assert cKDTree(pts).query(pts, k=2)[0][:, 1].min() > 1e-9
        d12 = cKDTree(views.points2).query(views.points1)[0]
        assert np.mean(d12 < 2 * VOXEL) > 0.9, kind


def test_noise_free_points_lie_on_the_box_faces():
    rng = np.random.default_rng(11)
    corner = C.box_corner((1.0, 1.0, 1.0))  # faces are the planes x=0, y=0, z=0
    views = C.render_corner_pair(corner, rng, VOXEL)
    for pts, nrm in ((views.points1, views.normals1), (views.points2, views.normals2)):
        assert np.abs(pts).min(axis=1).max() < 1e-9
        assert np.all(pts <= 1e-9) and np.all(pts >= -1 - 1e-9)
        # the normal is the axis of the face the point lies on
        on = np.argmin(np.abs(pts), axis=1)
        np.testing.assert_allclose(np.abs(nrm[np.arange(len(pts)), on]), 1.0, atol=1e-12)
    noisy = C.render_corner_pair(corner, np.random.default_rng(11), VOXEL, noise_sigma=0.01)
    off = np.abs(noisy.points1).min(axis=1)
    assert 0.002 < np.median(off) < 0.02


def test_deterministic_from_seed():
    a = C.generate_corner_views(4, seed=123, voxel_size=VOXEL, noise_sigma=0.005)
    b = C.generate_corner_views(4, seed=123, voxel_size=VOXEL, noise_sigma=0.005)
    c = C.generate_corner_views(4, seed=124, voxel_size=VOXEL, noise_sigma=0.005)
    assert len(a) == 4
    for x, y in zip(a, b):
        for name in ("points1", "normals1", "points2", "normals2", "apex", "cam1", "cam2", "K"):
            np.testing.assert_array_equal(getattr(x, name), getattr(y, name))
        assert (x.score, x.kind, x.num_faces, x.apex_index1) == (y.score, y.kind, y.num_faces,
                                                                 y.apex_index1)
    assert any(x.points1.shape != z.points1.shape or not np.array_equal(x.points1, z.points1)
               for x, z in zip(a, c))
    # sample i depends only on (seed, i)
    first = C.generate_corner_views(1, seed=123, voxel_size=VOXEL, noise_sigma=0.005)[0]
    np.testing.assert_array_equal(first.points2, a[0].points2)


# ------------------------------------------------------------------ stage-1 data statistics

#: Statistics of 128 stage-1 corners (seed 0, built as load_or_build_stage1 builds them), measured
#: with the former z-buffer rasteriser (commit 54a7686). Rendering with RaycastingScene gives the
#: same views up to which of two points equally close to a voxel's centroid is kept.
STAGE1_REFERENCE = {
    "points_mean": 907.50391, "points_p10": 310.0, "points_p50": 864.5, "points_p90": 1555.5,
    "apex_dist_mean": 0.02482, "patch_nodes_mean": 130.08594, "value_mean": 0.18039, "value_ge_half": 0.04585,
    "score_mean": 0.67198, "score_std": 0.272,
}
STAGE1_REFERENCE_KINDS = {"prism": 14, "curved_pyramid": 21, "rounded_cone": 10, "pyramid": 30, "box": 16,
                          "flat": 9, "cone": 21, "box_inner": 7}
#: Relative tolerance per statistic.
STAGE1_TOLERANCE = {"points": 0.01, "apex_dist": 0.03, "patch_nodes": 0.02, "value": 0.03, "score": 0.01}


def stage1_statistics(views, data) -> dict[str, float]:
    points = np.array([[len(v.points1), len(v.points2)] for v in views]).ravel()
    apex_dist = [np.linalg.norm(p[i] - v.apex) for v in views
                 for p, i in ((v.points1, v.apex_index1), (v.points2, v.apex_index2))]
    values = data.values[data.mask]
    return {"points_mean": points.mean(), "points_p10": np.percentile(points, 10),
            "points_p50": np.median(points), "points_p90": np.percentile(points, 90),
            "apex_dist_mean": np.mean(apex_dist), "patch_nodes_mean": data.mask.sum(-1).mean(),
            "value_mean": values.mean(), "value_ge_half": (values >= 0.5).mean(),
            "score_mean": data.scores.mean(), "score_std": data.scores.std()}


def test_stage1_statistics_match_the_reference():
    views = C.generate_corner_views(64, seed=0, voxel_size=VOXEL) + C.generate_corner_views(64, seed=64, voxel_size=VOXEL)
    stats = stage1_statistics(views, corner_patches(views, seed=0))
    for name, ref in STAGE1_REFERENCE.items():
        rel = next(tol for prefix, tol in STAGE1_TOLERANCE.items() if name.startswith(prefix))
        assert stats[name] == pytest.approx(ref, rel=rel), name
    kinds = {k: sum(v.kind == k for v in views) for k in C.CORNER_KINDS}
    assert all(abs(kinds[k] - n) <= 1 for k, n in STAGE1_REFERENCE_KINDS.items()), kinds
