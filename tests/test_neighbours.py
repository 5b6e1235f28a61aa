"""Ball queries through Open3D's hybrid search against scipy's KD-tree, and the spread member pool."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from graphite_features.neighbours import PointIndex
from graphite_features.patches import SPREAD_POOL_MIN, gather_patches


@pytest.mark.parametrize("k", [5, 60, 400])
def test_ball_matches_the_kd_tree(k):
    pts = np.random.default_rng(0).random((300, 3))
    queries = pts[::7]
    dist, index = PointIndex(pts).ball(queries, 0.25, k)
    ref_d, ref_i = cKDTree(pts).query(queries, k=min(k, len(pts)), distance_upper_bound=0.25)
    ref_d, ref_i = ref_d.reshape(len(queries), -1), ref_i.reshape(len(queries), -1)
    assert dist.shape == index.shape == ref_d.shape
    np.testing.assert_array_equal(np.isinf(dist), np.isinf(ref_d))  # the same slots are unused
    np.testing.assert_allclose(dist[np.isfinite(dist)], ref_d[np.isfinite(ref_d)], rtol=0, atol=1e-12)
    assert (index[np.isinf(dist)] == len(pts)).all()  # scipy's "no neighbour" index
    for row, ref_row, d in zip(index, ref_i, dist):
        assert set(row[np.isfinite(d)]) == set(ref_row[np.isfinite(d)])
        assert (np.diff(d[np.isfinite(d)]) >= 0).all()  # nearest first


def test_ball_answers_follow_a_new_radius():
    pts = np.random.default_rng(1).random((200, 3))
    index = PointIndex(pts)
    small = np.isfinite(index.ball(pts[:10], 0.1, 50)[0]).sum()
    large = np.isfinite(index.ball(pts[:10], 0.3, 50)[0]).sum()
    assert large > small


def test_spread_patches_of_few_members_still_cover_the_ball():
    """With 32 members the pool is not 4 x 32 nearest points but at least SPREAD_POOL_MIN: the
    farthest member lies near the ball's edge, not at the 128th neighbour."""
    g = np.linspace(-1, 1, 81)
    xx, yy = np.meshgrid(g, g)
    plane = np.column_stack([xx.ravel(), yy.ravel(), np.zeros(xx.size)])  # 0.025 spacing
    centre = np.array([np.argmin(np.linalg.norm(plane, axis=1))])
    assert np.sum(np.linalg.norm(plane, axis=1) <= 0.4) < SPREAD_POOL_MIN  # the pool holds the whole ball
    p = gather_patches(cKDTree(plane), plane, centre, 0.4, 32, sampling="spread")
    reach = np.linalg.norm(plane[p.index[0, p.mask[0]]], axis=1).max()
    assert reach > 0.38
    nearest_128 = np.sort(np.linalg.norm(plane, axis=1))[127]
    assert nearest_128 < 0.2  # what a pool of 4 x 32 would have reached
