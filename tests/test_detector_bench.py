"""The detector benchmark's pieces: the three selections and repeatability under a known pose."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from graphite_bench.detector import REPEAT_DISTANCE, markdown, repeatability, select


def test_selections_keep_k_distinct_rows_and_the_score_one_keeps_the_best():
    rng = np.random.default_rng(0)
    positions, scores = rng.random((200, 3)), rng.random(200)
    for kind in ("score", "random", "fps"):
        rows = select(kind, 50, positions, scores, rng_seed=3)
        assert len(rows) == 50 and len(set(rows.tolist())) == 50
        np.testing.assert_array_equal(rows, select(kind, 50, positions, scores, rng_seed=3))  # seeded
    top = select("score", 50, positions, scores, 0)
    assert scores[top].min() >= np.sort(scores)[-50]
    spread = select("fps", 20, positions, scores, 0)
    clumped = select("score", 20, positions, np.where(positions[:, 0] < 0.2, 1.0, 0.0), 0)
    assert cKDTree(positions[spread]).query(positions[spread], k=2)[0][:, 1].min() > \
        cKDTree(positions[clumped]).query(positions[clumped], k=2)[0][:, 1].min()
    assert len(select("score", 500, positions, scores, 0)) == 200  # never more than there are


def test_repeatability_counts_only_the_overlap_and_follows_the_pose():
    rng = np.random.default_rng(1)
    cloud = rng.random((4000, 3)) * [2.0, 2.0, 0.01]
    T = np.eye(4)
    T[:3, 3] = (0.5, 0.0, 0.0)
    target = cloud @ T[:3, :3].T + T[:3, 3]
    tree = cKDTree(target)
    kept = cloud[:300]
    assert repeatability(kept, kept @ T[:3, :3].T + T[:3, 3], tree, T) == 1.0  # the same points, moved
    lifted = kept @ T[:3, :3].T + T[:3, 3] + [0, 0, 3 * REPEAT_DISTANCE]  # off the (flat) cloud by 0.3 m
    assert repeatability(kept, lifted, tree, T) == 0.0
    far = np.eye(4)
    far[:3, 3] = (10.0, 0.0, 0.0)
    assert np.isnan(repeatability(kept, kept, tree, far))  # nothing overlaps


def test_markdown_has_a_row_per_k():
    cell = {"repeatability": 0.5, "fmr": 0.25, "rr": 0.125}
    result = {f"3DMatch/{s}/{k}": cell for s in ("score", "random", "fps") for k in (250, 500)}
    text = markdown(result, [250, 500], ["3DMatch"])
    assert "| 250 | 50.0 / 25.0 / 12.5 |" in text and text.count("\n| 500 |") == 1


@pytest.mark.slow
def test_the_detector_benchmark_runs_on_a_real_pair(tmp_path):
    from conftest import data_path

    from graphite_bench.detector import run

    result = run(data_path(), ["3dmatch_redkitchen"], ["3DMatch"], 1, [100], tmp_path, log=lambda *_: None)
    assert set(result) == {f"3DMatch/{s}/100" for s in ("score", "random", "fps")}
    for cell in result.values():
        assert 0 <= cell["repeatability"] <= 1 and cell["per_scene"]["3dmatch_redkitchen"]["pairs"] == 1
    assert len(list(tmp_path.glob("*.npz"))) == 2  # both fragments cached


def test_score_nms_keeps_better_patches_apart_and_fills_up_to_k():
    from graphite_bench.detector import suppressed_by_score

    rng = np.random.default_rng(2)
    positions = np.vstack([rng.normal(0, 0.01, (100, 3)), rng.uniform(1, 3, (100, 3))])  # a tight clump, then spread points
    scores = np.r_[np.full(100, 0.9) + rng.random(100) * 0.01, rng.random(100) * 0.5]  # the clump scores best
    rows = suppressed_by_score(positions, scores, 20, 0.1)
    assert len(rows) == 20 and len(set(rows.tolist())) == 20
    assert rows[0] == np.argmax(scores) and (rows[1:] >= 100).all()  # one patch of the clump, then the spread ones
    kept = positions[rows]
    assert cKDTree(kept).query(kept, k=2)[0][:, 1].min() >= 0.1
    everything = suppressed_by_score(positions, scores, 200, 0.1)  # more than survive: the suppressed fill up, best first
    assert len(everything) == 200 and sorted(everything.tolist()) == list(range(200))
    np.testing.assert_array_equal(select("score-nms", 20, positions, scores, 0), rows)
