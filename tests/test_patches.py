"""Seeds, patch gathering with masks, and the local reference frame."""

import numpy as np
import pytest
from conftest import rigid
from scipy.spatial import cKDTree

from graphite_features.errors import InvalidArgumentError
from graphite_features.network import FRAMES
from graphite_features.patches import (
    canonical_node_features,
    farthest_point_seeds,
    gather_patches,
    gather_patches_at_radii,
    local_reference_frames,
    select_seeds,
)


def test_select_seeds_forms():
    pts = np.random.default_rng(0).random((100, 3))
    assert len(select_seeds(pts, None, default_count=30)) == 30
    np.testing.assert_array_equal(select_seeds(pts, None, default_count=500), np.arange(100))
    np.testing.assert_array_equal(select_seeds(pts, "all", default_count=5), np.arange(100))
    r = select_seeds(pts, 20, default_count=5, method="random", rng_seed=3)
    assert len(np.unique(r)) == 20
    np.testing.assert_array_equal(r, select_seeds(pts, 20, default_count=5, method="random", rng_seed=3))
    np.testing.assert_array_equal(select_seeds(pts, [5, 5, 7], default_count=5), [5, 5, 7])
    for bad in ([100], [-1], [1.5], 0, "some", [[1, 2]]):
        with pytest.raises(InvalidArgumentError):
            select_seeds(pts, bad, default_count=5)
    with pytest.raises(InvalidArgumentError, match="seed_method"):
        select_seeds(pts, 5, default_count=5, method="grid")


def test_fps_on_a_large_cloud_samples_a_random_pool_and_still_covers_it():
    """Past FPS_POOL_PER_SEED points per seed, FPS runs on a random pool of that size: distinct,
    seeded seeds that cover the cloud nearly as well as FPS on every point."""
    from graphite_features.patches import FPS_POOL_PER_SEED

    pts = np.random.default_rng(2).random((FPS_POOL_PER_SEED * 20 + 1, 3)) * [4.0, 4.0, 0.1]
    idx = select_seeds(pts, 20, default_count=20, rng_seed=5)
    assert idx.dtype == np.int64 and len(np.unique(idx)) == 20
    np.testing.assert_array_equal(idx, select_seeds(pts, 20, default_count=20, rng_seed=5))
    assert not np.array_equal(idx, select_seeds(pts, 20, default_count=20, rng_seed=6))
    full = farthest_point_seeds(pts, 20, start=int(idx[0]))
    cover = lambda seeds: cKDTree(pts[seeds]).query(pts)[0].max()  # noqa: E731
    assert cover(idx) < 1.15 * cover(full)
    small = pts[: FPS_POOL_PER_SEED * 20]  # at the pool size: FPS on every point, as before
    rng = np.random.default_rng(5)
    np.testing.assert_array_equal(select_seeds(small, 20, default_count=20, rng_seed=5),
                                  farthest_point_seeds(small, 20, start=int(rng.integers(len(small)))))


def test_farthest_point_seeds_are_distinct_and_spread():
    pts = np.random.default_rng(1).random((2000, 3))
    idx = farthest_point_seeds(pts, 50, start=0)
    assert len(np.unique(idx)) == 50 and idx[0] == 0
    spread = cKDTree(pts[idx]).query(pts[idx], k=2)[0][:, 1].min()
    rand = cKDTree(pts[:50]).query(pts[:50], k=2)[0][:, 1].min()
    assert spread > rand  # FPS keeps seeds apart


def test_short_patches_are_masked_never_padded_from_outside():
    rng = np.random.default_rng(2)
    pts = np.vstack([rng.normal(0, 0.01, (10, 3)), rng.uniform(2, 3, (500, 3))])  # a tiny isolated cluster
    tree = cKDTree(pts)
    p = gather_patches(tree, pts, np.array([0, 400]), radius=0.2, num_points=64)
    assert p.mask[0].sum() == 10, "the isolated cluster has only 10 points in reach"
    assert set(p.index[0, p.mask[0]]) == set(range(10))
    assert (p.index[0, ~p.mask[0]] == 0).all()  # masked slots repeat the seed
    d = np.linalg.norm(pts[p.index] - pts[p.seeds][:, None], axis=2)
    assert (d[p.mask] <= 0.2).all()
    assert p.index[1, 0] == 400 and p.mask[:, 0].all()


def test_knn_patches_without_radius():
    pts = np.random.default_rng(3).random((300, 3))
    p = gather_patches(cKDTree(pts), pts, np.array([0, 1]), radius=None, num_points=20)
    assert p.mask.all()
    d = np.linalg.norm(pts[p.index] - pts[p.seeds][:, None], axis=2)
    np.testing.assert_allclose(p.radius, d.max(axis=1))


def test_lrf_is_a_rotation_and_equivariant(duck_cloud):
    pts, nrm = duck_cloud[:, :3], duck_cloud[:, 3:]
    seeds = np.arange(0, 3000, 37)
    p = gather_patches(cKDTree(pts), pts, seeds, 0.3, 128)
    rel = pts[p.index] - pts[p.seeds][:, None]
    frames = local_reference_frames(rel, p.mask, p.radius)
    eye = np.broadcast_to(np.eye(3), frames.shape)
    np.testing.assert_allclose(np.einsum("sji,sjk->sik", frames, frames), eye, atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(frames), 1.0, atol=1e-9)
    T = rigid()
    moved = pts @ T[:3, :3].T + T[:3, 3]
    f1, _ = canonical_node_features(pts, nrm, p)
    f2, _ = canonical_node_features(moved, nrm @ T[:3, :3].T, gather_patches(cKDTree(moved), moved, seeds, 0.3, 128))
    np.testing.assert_allclose(f1, f2, atol=1e-5)
    assert (np.abs(f1[..., :3]) <= 1 + 1e-6).all()  # scaled into the unit ball
    assert (f1[..., 5][p.mask] >= 0).all()  # normals oriented to the frame's +z


def test_features_ignore_normal_signs(duck_cloud):
    pts, nrm = duck_cloud[:, :3], duck_cloud[:, 3:]
    flips = np.where(np.random.default_rng(0).random(len(pts)) < 0.5, -1.0, 1.0)[:, None]
    p = gather_patches(cKDTree(pts), pts, np.arange(0, 3000, 100), 0.3, 64)
    np.testing.assert_array_equal(canonical_node_features(pts, nrm, p)[0], canonical_node_features(pts, nrm * flips, p)[0])


@pytest.mark.parametrize("frame", FRAMES)
def test_every_frame_rule_is_a_rotation_and_equivariant_with_the_viewpoint(duck_cloud, frame):
    pts, nrm = duck_cloud[:, :3], duck_cloud[:, 3:]
    seeds = np.arange(0, 3000, 37)
    p = gather_patches(cKDTree(pts), pts, seeds, 0.3, 128)
    rel = pts[p.index] - pts[p.seeds][:, None]
    viewpoint = np.array([0.2, -3.0, 1.5])
    frames = local_reference_frames(rel, p.mask, p.radius, frame, viewpoint[None] - pts[seeds])
    np.testing.assert_allclose(np.einsum("sji,sjk->sik", frames, frames), np.broadcast_to(np.eye(3), frames.shape), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(frames), 1.0, atol=1e-9)
    assert (np.einsum("si,si->s", frames[:, :, 2], viewpoint[None] - pts[seeds]) >= 0).all()  # z faces the sensor
    T = rigid()
    moved = pts @ T[:3, :3].T + T[:3, 3]
    q = gather_patches(cKDTree(moved), moved, seeds, 0.3, 128)
    for vp, vp_moved in ((None, None), (viewpoint, viewpoint @ T[:3, :3].T + T[:3, 3])):
        f1, _ = canonical_node_features(pts, nrm, p, frame, vp)
        f2, _ = canonical_node_features(moved, nrm @ T[:3, :3].T, q, frame, vp_moved)
        np.testing.assert_allclose(f1, f2, atol=1e-5)


def test_toldi_x_axis_survives_resampling_of_a_near_planar_patch():
    """A plane with one bump: SHOT's largest-variance x is arbitrary there, TOLDI's points at the bump."""
    def patch(seed):
        rng = np.random.default_rng(seed)
        xy = rng.uniform(-0.3, 0.3, (4000, 2))
        h = 0.03 * np.exp(-((xy[:, 0] - 0.12) ** 2 + (xy[:, 1] - 0.05) ** 2) / 0.003) + rng.normal(0, 0.001, 4000)
        pts = np.column_stack([xy, h])
        pts = np.vstack([[0.0, 0.0, 0.0], pts])
        p = gather_patches(cKDTree(pts), pts, np.array([0]), 0.25, 400)
        rel = pts[p.index] - pts[p.seeds][:, None]
        return {f: local_reference_frames(rel, p.mask, p.radius, f, np.array([[0.0, 0.0, 1.0]]))[0] for f in FRAMES}

    toward_bump = np.array([0.12, 0.05, 0.0]) / np.linalg.norm([0.12, 0.05])
    for seed in range(5):
        frames = patch(seed)
        assert frames["toldi"][:, 0] @ toward_bump > np.cos(np.radians(10))
        assert frames["toldi"][2, 2] > 0.99


def test_exactly_flat_patches_get_a_frame_without_nan():
    g = np.stack(np.meshgrid(np.linspace(-1, 1, 21), np.linspace(-1, 1, 21)), -1).reshape(-1, 2)
    pts = np.column_stack([g, np.zeros(len(g))])
    p = gather_patches(cKDTree(pts), pts, np.array([220, 0]), 0.5, 64)
    rel = pts[p.index] - pts[p.seeds][:, None]
    frames = local_reference_frames(rel, p.mask, p.radius, "toldi")
    assert np.isfinite(frames).all()
    np.testing.assert_allclose(np.linalg.det(frames), 1.0, atol=1e-9)


def test_spread_patches_cover_the_ball_on_a_dense_cloud():
    """225 nearest points of a 2.5 cm grid reach 0.21 m; spread members reach the 0.4 m radius, evenly."""
    g = np.stack(np.meshgrid(np.arange(-40, 41), np.arange(-40, 41)), -1).reshape(-1, 2) * 0.025
    pts = np.column_stack([g, np.zeros(len(g))])
    seeds = np.array([len(pts) // 2, 0])  # the centre, and a corner of the grid (a quarter disc)
    tree = cKDTree(pts)
    near = gather_patches(tree, pts, seeds, 0.4, 225)
    spread = gather_patches(tree, pts, seeds, 0.4, 225, sampling="spread")
    reach = lambda p: np.linalg.norm(pts[p.index] - pts[p.seeds][:, None], axis=2).max(axis=1)  # noqa: E731
    assert reach(near)[0] < 0.22 and reach(spread)[0] > 0.39
    assert spread.mask[0].all() and (spread.index[:, 0] == seeds).all()
    assert len(np.unique(spread.index[0])) == 225
    assert spread.mask[1].sum() == near.mask[1].sum() < 225  # a quarter disc holds fewer: all kept, rest masked
    d = np.linalg.norm(pts[spread.index[0]] - pts[seeds[0]], axis=1)
    # evenly spread over the disc: about a quarter of the members in the inner half of the radius
    assert 0.2 < (d < 0.2).mean() < 0.3
    # balls with fewer points than the patch size are the same under both rules
    small = gather_patches(tree, pts, seeds, 0.1, 225, sampling="spread")
    nearest = gather_patches(tree, pts, seeds, 0.1, 225)
    np.testing.assert_array_equal(small.mask, nearest.mask)  # the same members; equidistant ones may come in another order
    np.testing.assert_array_equal(np.sort(small.index, axis=1), np.sort(nearest.index, axis=1))


def test_spread_members_do_not_change_with_the_units():
    """A grid holds many equidistant neighbours; scaling the cloud must not change which of them are members."""
    rng = np.random.default_rng(0)
    g = np.stack(np.meshgrid(np.arange(-30, 31), np.arange(-30, 31)), -1).reshape(-1, 2) * 0.025
    pts = np.column_stack([g, 0.01 * rng.integers(0, 3, len(g))])  # quantised heights: exact distance ties
    seeds = rng.choice(len(pts), 50, replace=False)
    a = gather_patches(cKDTree(pts), pts, seeds, 0.4, 225, sampling="spread")
    b = gather_patches(cKDTree(pts * 1000.0), pts * 1000.0, seeds, 400.0, 225, sampling="spread")
    np.testing.assert_array_equal(a.index, b.index)
    np.testing.assert_array_equal(a.mask, b.mask)
    assert a.mask.sum(axis=1).min() == 225  # every ball holds more than 225 points: all slots are real members


def test_spread_pool_cut_does_not_depend_on_the_search_order_of_tied_points():
    """Balls of more than SPREAD_POOL_MIN grid points: the pool is cut at a rank where many points
    are equidistant; which of them stay must follow the point indices, not the search's internal
    order, so translated and rescaled clouds keep the same members."""
    rng = np.random.default_rng(1)
    g = np.stack(np.meshgrid(np.arange(-40, 41), np.arange(-40, 41)), -1).reshape(-1, 2) * 0.025
    pts = np.column_stack([g, np.zeros(len(g))])
    seeds = rng.choice(np.flatnonzero(np.abs(g).max(axis=1) < 0.3), 20, replace=False)
    a = gather_patches(cKDTree(pts), pts, seeds, 0.55, 225, sampling="spread")
    moved = pts * 1000.0 + np.array([123456.7, -98765.4, 4321.0])
    b = gather_patches(cKDTree(moved), moved, seeds, 550.0, 225, sampling="spread")
    assert (np.linalg.norm(pts[:, None] - pts[seeds][None], axis=2) <= 0.55).sum(axis=0).min() > 900
    np.testing.assert_array_equal(a.index, b.index)


@pytest.mark.parametrize("sampling", ["spread", "nearest"])
def test_radii_from_one_search_are_the_patches_of_each_radius_alone(sampling):
    """A dense grid (1 cm: pools cut at every radius) beside a sparse one (5 cm: balls short of
    the pool), with quantised heights so that many neighbours tie: one search at the largest
    radius gives, for every radius, exactly the patches its own search gives."""
    rng = np.random.default_rng(3)
    dense = np.stack(np.meshgrid(np.arange(-50, 51), np.arange(-50, 51)), -1).reshape(-1, 2) * 0.01
    sparse = np.stack(np.meshgrid(np.arange(-12, 13), np.arange(-12, 13)), -1).reshape(-1, 2) * 0.05 + [2.0, 0.0]
    xy = np.concatenate([dense, sparse])
    pts = np.column_stack([xy, 0.01 * rng.integers(0, 3, len(xy))])
    seeds = np.concatenate([rng.choice(len(dense), 20, replace=False), len(dense) + rng.choice(len(sparse), 20, replace=False)])
    radii = [0.3, 0.4, 0.15]
    together = gather_patches_at_radii(cKDTree(pts), pts, seeds, radii, 225, sampling=sampling)
    for r, p in zip(radii, together):
        alone = gather_patches(cKDTree(pts), pts, seeds, r, 225, sampling=sampling)
        np.testing.assert_array_equal(p.index, alone.index)
        np.testing.assert_array_equal(p.mask, alone.mask)
        np.testing.assert_array_equal(p.radius, alone.radius)
    assert together[1].mask[:20].all() and not together[2].mask[20:].all()  # cut pools and short balls both met


def test_knn_patches_have_one_radius_only():
    pts = np.random.default_rng(4).random((200, 3))
    with pytest.raises(InvalidArgumentError, match="one radius"):
        gather_patches_at_radii(cKDTree(pts), pts, np.arange(5), [None, 0.2], 20)
