"""The outdoor ETH benchmark (graphite_bench.eth): the pair list and the scans' frames, overlap keypoints,
feature matching on a hand-made pair with known answers, the summaries and tables, register's stages
against register itself, scale-free registration, and real runs of the part."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from conftest import DATA, data_path, rigid
from scipy.spatial import cKDTree

import graphite_features as gf
from graphite_bench.cli import main as bench_main
from graphite_bench.descriptors import DescriptorCache
from graphite_bench.eth import (
    PAIR_LIST,
    SCENES,
    TUTORIAL,
    feature_matching,
    find_scenes,
    fpfh_max_nn,
    markdown,
    subset,
    summaries,
)
from graphite_bench.overlap import in_overlap, keypoint_ceiling, moved, overlap_keypoints
from graphite_bench.pair_protocol import Thresholds
from graphite_bench.plain_pipeline import register_tutorial
from graphite_bench.realscan import write_outputs
from graphite_bench.register_stages import StageMethod
from graphite_bench.threedmatch import SCANS, scene_pairs
from graphite_features.errors import InvalidArgumentError
from graphite_features.metrics import registration_success, relative_pose_errors
from graphite_features.registration import register_described

TH = Thresholds(tau1=0.1, tau2=0.05)


def _scan(scene: str, k: int) -> np.ndarray:
    return np.load(data_path("scans", scene, f"cloud_bin_{k}.npy")).astype(np.float64)


# --------------------------------------------------------------------------- pair list and frames
def test_eth_pair_lists_read_source_j_target_i_and_map_j_into_i():
    root = data_path("scans")
    lists = {scene: scene_pairs(root, scene, PAIR_LIST) for scene in SCENES}
    assert [len(p) for p in lists.values()] == [184, 115]
    p = lists["eth_gazebo_summer"][0]
    assert (p.name, p.source, p.target, p.group) == ("eth_gazebo_summer:0_1", "eth_gazebo_summer/cloud_bin_1",
                                                      "eth_gazebo_summer/cloud_bin_0", "eth_gazebo_summer")
    p = lists["eth_gazebo_summer"][60]  # scans 4 and 8: the pose lays most of 8 on 4, its inverse little beyond the ground
    assert (p.source, p.target) == ("eth_gazebo_summer/cloud_bin_8", "eth_gazebo_summer/cloud_bin_4")
    src, tgt = _scan("eth_gazebo_summer", 8)[::4], cKDTree(_scan("eth_gazebo_summer", 4))
    near = lambda T: float(np.mean(tgt.query(moved(src, T))[0] < 0.1))  # noqa: E731
    assert near(p.T_gt) > 0.5 and near(np.linalg.inv(p.T_gt)) < near(p.T_gt) / 3


def test_find_scenes_lists_the_eth_folders_with_a_pair_list(tmp_path):
    assert set(SCENES) <= set(find_scenes(DATA))
    (tmp_path / "scans" / "eth_a" / "ETH").mkdir(parents=True)
    (tmp_path / "scans" / "eth_a" / "ETH" / "gt.log").write_text("")
    (tmp_path / "scans" / "eth_b").mkdir()
    (tmp_path / "scans" / "3dmatch_c" / "ETH").mkdir(parents=True)
    assert find_scenes(tmp_path) == ["eth_a"]
    assert find_scenes(tmp_path / "missing") == []


def _blocked_share(points: np.ndarray, tree: cKDTree, origin: np.ndarray, ends: np.ndarray) -> float:
    """Share of segments origin -> end passing within 3.5 cm of a point more than 0.5 m before the end."""
    steps = np.linspace(0.05, 1.0, 40)
    along = origin + (ends - origin)[:, None, :] * steps[None, :, None]
    length = np.linalg.norm(ends - origin, axis=1)
    counted = ((1 - steps)[None, :] * length[:, None] > 0.5) & ((steps[None, :] * length[:, None]) > 0.3)
    d, _ = tree.query(along.reshape(-1, 3), distance_upper_bound=0.05)
    return float(((d.reshape(along.shape[:2]) < 0.035) & counted).any(1).mean())


@pytest.mark.parametrize("scene", SCENES)
def test_each_scan_is_seen_from_just_above_its_origin(scene):
    """Each scan is in its scanner's frame: rays to the points above 1 m pass by the other points more
    freely from 0.25 m above the origin (where the laser sits on its mount) than from 0.75 m beside,
    above or below that point. The benchmark's sensor, (0, 0, 0), is 0.25 m from it."""
    points = _scan(scene, 7)
    tree = cKDTree(points)
    high = np.flatnonzero(points[:, 2] > 1.0)
    ends = points[np.random.default_rng(0).choice(high, 600, replace=False)]
    laser = np.array([0.0, 0.0, 0.25])
    at_laser = _blocked_share(points, tree, laser, ends)
    for step in np.vstack([0.75 * np.eye(3), -0.75 * np.eye(3)]):
        assert at_laser < _blocked_share(points, tree, laser + step, ends), step


# --------------------------------------------------------------------------- overlap and feature matching
def test_in_overlap_keeps_the_candidates_the_pose_puts_near_the_other_cloud():
    other = np.stack(np.meshgrid(np.arange(4.0), np.arange(3.0), [0.0]), -1).reshape(-1, 3)  # 12 points 1 m apart
    T = rigid(1, translation=(0.2, 0.1, 0.0))
    points = moved(np.vstack([other[:5] + [0.04, 0, 0], other[:3] + [0, 0, 0.5]]), np.linalg.inv(T))
    np.testing.assert_array_equal(in_overlap(points, np.arange(8), other, T, 0.1), np.arange(5))
    np.testing.assert_array_equal(in_overlap(points, [7, 4, 1], other, T, 0.1), [4, 1])  # their order, kept
    np.testing.assert_array_equal(in_overlap(points, np.arange(8), other, T, 0.6), np.arange(8))
    s, t = overlap_keypoints(points, np.arange(8), other, np.arange(12), T, 0.1)
    np.testing.assert_array_equal(s, np.arange(5))
    np.testing.assert_array_equal(t, np.arange(5))  # the target side under the inverse pose
    with pytest.raises(InvalidArgumentError):
        in_overlap(points, [8], other, T, 0.1)


def test_keypoint_ceiling_counts_source_keypoints_with_a_target_keypoint_within_tau1():
    tgt = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]])
    T = rigid(2, translation=(0.0, 0.5, 0.0))
    src = moved(np.array([[0.05, 0, 0], [1.5, 0, 0], [2, 0.08, 0], [5, 0, 0]]), np.linalg.inv(T))
    assert keypoint_ceiling(src, tgt, T, 0.1) == pytest.approx(0.5)
    assert keypoint_ceiling(src[:0], tgt, T, 0.1) == 0.0


def _hand_made_pair():
    """Target: 20 points 1 m apart; source: 15 of them moved by inv(T) (overlap) and 5 far away.

    Overlap sources 0-9 carry their target's descriptor; 10-14 the descriptor of target 19, which is
    not in the overlap and not theirs; the far sources 15-19 carry targets 15-19's. Target 19 is a
    keypoint of the pool but far from every source point.
    """
    tgt = np.stack([np.arange(20.0), np.zeros(20), np.zeros(20)], 1)
    T = rigid(4, translation=(1.0, -2.0, 0.5))
    src_local = np.vstack([tgt[:15], tgt[15:] + [0, 30.0, 0]])
    src = moved(src_local, np.linalg.inv(T))
    eye = np.eye(20, dtype=np.float32)
    tgt_desc = eye
    src_desc = eye.copy()
    src_desc[10:15] = eye[19] + 0.01 * eye[10:15]
    return src, tgt, src_desc, tgt_desc, T


def test_feature_matching_scores_only_the_overlap_and_all_keypoints_with_mutual_matches():
    src, tgt, src_desc, tgt_desc, T = _hand_made_pair()
    pool = np.arange(20)
    r = feature_matching(src, tgt, pool, pool, {"m": (src_desc, tgt_desc)}, T, 0.1)["m"]
    assert (r["keypoints_source"], r["keypoints_target"]) == (15, 15)
    assert r["overlap"] == pytest.approx(0.75) and r["ceiling"] == pytest.approx(1.0)
    # in the overlap: 0-9 right; 10-14 have no target 19 to go to, so their nearest overlap targets are 10-14 (right too)
    assert r["matches"] == 15 and r["inlier_ratio"] == pytest.approx(1.0) and r["inlier_ratio_mutual"] == pytest.approx(1.0)
    # over every keypoint, mutual: 0-9 right; 10-14 want target 19, which prefers source 19 (its own descriptor);
    # 15-19 pair with targets 15-19, wrong (30 m away)
    assert r["inlier_ratio_all_mutual"] == pytest.approx(10 / 15)


def test_feature_matching_counts_wrong_matches_inside_the_overlap():
    src, tgt, src_desc, tgt_desc, T = _hand_made_pair()
    src_desc = src_desc.copy()
    src_desc[10:15] = tgt_desc[0] + 0.01 * np.eye(20, dtype=np.float32)[10:15]  # all point at target 0
    r = feature_matching(src, tgt, np.arange(20), np.arange(20), {"m": (src_desc, tgt_desc)}, T, 0.1)["m"]
    assert r["inlier_ratio"] == pytest.approx(10 / 15) and r["matches_mutual"] == 10 and r["inlier_ratio_mutual"] == 1.0


def test_fpfh_cap_grows_with_the_disc_area():
    assert fpfh_max_nn(5) == 100 and fpfh_max_nn(10) == 400 and fpfh_max_nn(12) == 576


def test_subset_is_seeded_and_in_order():
    items = list(range(50))
    a = subset(items, 7, 1)
    assert a == subset(items, 7, 1) and a == sorted(a) and len(set(a)) == 7
    assert subset(items, None, 1) == items and subset(items, 80, 1) == items


# --------------------------------------------------------------------------- summaries and tables
def _record(scene, pair, method, success, ir=0.1, rre=1.0, rte=0.05, seconds=2.0):
    r = {"benchmark": "ETH", "group": scene, "pair": f"{scene}:{pair}", "method": method, "overlap": 0.5, "ceiling": 0.4,
         "success": success, "rre": rre, "rte": rte, "seconds": seconds}
    if method != TUTORIAL:
        r.update(inlier_ratio=ir, inlier_ratio_mutual=ir, matches=10, matches_mutual=5, inlier_ratio_all_mutual=ir / 2)
    return r


def _records():
    rows = []
    # scene a: 4 pairs, b: 1 pair. graphite: a 3/4, b 1/1; fpfh 5 v: a 4/4, b 0/1; fpfh 8 v: a 2/4, b 1/1.
    outcomes = {"graphite": ([1, 1, 1, 0], [1]), "fpfh 5 v": ([1, 1, 1, 1], [0]), "fpfh 8 v": ([1, 1, 0, 0], [1])}
    for method, (a, b) in outcomes.items():
        rows += [_record("a", k, method, bool(ok), ir=0.2 if ok else 0.01) for k, ok in enumerate(a)]
        rows += [_record("b", k, method, bool(ok), ir=0.2 if ok else 0.01, seconds=6.0) for k, ok in enumerate(b)]
    rows[0]["rre"] = 10.0  # a success, but not a strict one
    rows += [_record("a", 0, TUTORIAL, True, seconds=100.0), _record("b", 0, TUTORIAL, False, seconds=300.0)]
    return rows


def test_summaries_average_scenes_not_pairs_and_mark_the_best_fpfh_by_recall():
    r = summaries(_records(), ["a", "b"], TH, ["graphite", "fpfh 5 v", "fpfh 8 v", TUTORIAL], ["fpfh 5 v", "fpfh 8 v"],
                  {"a:0", "b:0"})
    g = r["mean"]["graphite"]
    assert g["rr"] == pytest.approx((0.75 + 1.0) / 2) and g["pairs"] == 5 and g["fmr"] == pytest.approx((0.75 + 1.0) / 2)
    assert g["rr_strict"] == pytest.approx((0.5 + 1.0) / 2)
    assert g["median_s"] == 2.0 and g["mean_s"] == pytest.approx((4 * 2 + 6) / 5)  # times over every pair
    assert r["mean"]["fpfh 5 v"]["rr"] == pytest.approx(0.5) and r["mean"]["fpfh 8 v"]["rr"] == pytest.approx(0.75)
    assert r["fpfh_best"] == "fpfh 8 v"  # pooled over pairs, 5 v would win (4/5 against 3/5)
    assert TUTORIAL not in r["mean"]
    plain = r["plain"]["mean"]
    assert plain[TUTORIAL]["rr"] == 0.5 and "fmr" not in plain[TUTORIAL] and plain["graphite"]["pairs"] == 2
    assert r["scenes"]["b"]["fpfh 5 v"]["rr"] == 0.0 and r["scenes"]["a"]["graphite"]["fmr_all_mutual"] == pytest.approx(0.75)


def test_tables_and_files_carry_the_command_machine_and_every_method(tmp_path):
    result = summaries(_records(), ["a", "b"], TH, ["graphite", "fpfh 5 v", "fpfh 8 v", TUTORIAL], ["fpfh 5 v", "fpfh 8 v"],
                       {"a:0", "b:0"})
    settings = {"scenes": ["a", "b"], "quick": False, "voxel": 0.05, "pairs": 5, "max_pairs": None, "plain_pair_names": ["a:0", "b:0"],
                "num_keypoints": 5000, "keypoint_seed": 0, "seed": 0, "viewpoint": (0.0, 0.0, 0.0), "weights": ["graphite-scans"],
                "patch_radius": {"graphite": 0.8}, "radius_scales": {"graphite": [1.0, 0.75]}, "fpfh_radii_voxels": [5.0, 8.0],
                "fpfh_max_nn": [100, 256], "thresholds": TH, "command": "graphite bench --parts eth --out X",
                "graphite_features": gf.__version__}
    result.update(records=_records(), settings=settings, machine="test machine, load 0", seconds={}, wall_s=12.0)
    text = markdown(result)
    assert "`graphite bench --parts eth --out X`" in text and "test machine" in text and gf.__version__ in text
    assert "| fpfh 8 v (best FPFH) | 5 | 75.0 |" in text and "| graphite | 5 | 87.5 | 75.0 | 87.5 |" in text
    assert "#### a" in text and "#### b" in text and f"| {TUTORIAL} | 2 | 50.0 |" in text
    write_outputs(tmp_path, "eth", result, text, settings, ("group", "pair", "method", "success", "seconds"))
    saved = json.loads((tmp_path / "eth.json").read_text())
    assert saved["mean"]["graphite"]["rr"] == pytest.approx(0.875) and saved["settings"]["thresholds"]["tau1"] == 0.1
    rows = list(csv.DictReader(open(tmp_path / "eth_pairs.csv")))
    assert len(rows) == len(_records()) and rows[-1]["method"] == TUTORIAL
    assert (tmp_path / "eth.md").read_text() == text


# --------------------------------------------------------------------------- register's stages
def _cropped_pair(scene: str = "eth_wood_autumn", record: int = 3, radius: float = 6.0):
    """Record ``record`` of a scene's list: (source, target) points within ``radius`` of their origins, T_gt."""
    p = scene_pairs(DATA / SCANS, scene, PAIR_LIST)[record]
    src, tgt = (_scan(scene, int(c.rsplit("_", 1)[1])) for c in (p.source, p.target))
    return src[np.linalg.norm(src, axis=1) < radius], tgt[np.linalg.norm(tgt, axis=1) < radius], p.T_gt


@pytest.mark.parametrize("features", ["graphite", pytest.param("fpfh", marks=pytest.mark.slow)])
def test_stages_with_cached_descriptions_give_register_s_pose(features, tmp_path):
    src, tgt, _ = _cropped_pair(radius=4.0)
    cfg = gf.RegistrationConfig(graphite_num_seeds=100, num_seeds=300)
    voxel, sensor, seed = 0.15, (0.0, 0.0, 0.0), 5
    direct = gf.register(src, tgt, voxel_size=voxel, features=features, viewpoint=sensor, seed=seed, config=cfg, num_threads=1)
    m = StageMethod(features, voxel, cfg, sensor)
    for cache in (DescriptorCache(tmp_path), DescriptorCache(tmp_path)):  # computed, then read
        s, t = m.prepare(src), m.prepare(tgt)
        ss, st = m.seeds(s, seed), m.seeds(t, seed + 1)
        (ds, _), (dt, _) = m.rows(cache, src, len(s.points), ss), m.rows(cache, tgt, len(t.points), st)
        staged = register_described(s, t, (ds, ss), (dt, st), voxel, config=cfg, seed=seed)
        np.testing.assert_array_equal(np.asarray(staged.transformation), np.asarray(direct.transformation))
    assert cache.hits == 2 and cache.misses == 0


@pytest.mark.parametrize("features", ["graphite", pytest.param("fpfh", marks=pytest.mark.slow)])
def test_register_is_scale_free_by_construction(features):
    """The same scans in units twice as large, at twice the voxel: the same prepared points (doubled), the
    same seeds and descriptors, and the same pose with its translation doubled. Every radius, distance and
    patch follows voxel_size, so nothing in register knows the units (the pose differs only by rounding)."""
    src, tgt, _ = _cropped_pair(radius=4.0)
    cfg = gf.RegistrationConfig(graphite_num_seeds=100, num_seeds=300)
    one, two = StageMethod(features, 0.15, cfg, (0, 0, 0)), StageMethod(features, 0.3, cfg, (0, 0, 0))
    p1, p2 = one.prepare(src), two.prepare(2 * src)
    np.testing.assert_array_equal(p2.points, 2 * p1.points)
    seeds = one.seeds(p1, 0)
    np.testing.assert_array_equal(two.seeds(p2, 0), seeds)
    np.testing.assert_array_equal(two.describe(2 * src, seeds), one.describe(src, seeds))
    a = gf.register(src, tgt, voxel_size=0.15, features=features, viewpoint=(0, 0, 0), seed=1, config=cfg, num_threads=1)
    b = gf.register(2 * src, 2 * tgt, voxel_size=0.3, features=features, viewpoint=(0, 0, 0), seed=1, config=cfg, num_threads=1)
    halved = np.asarray(b.transformation).copy()
    halved[:3, 3] /= 2
    rre, rte = relative_pose_errors(halved, a.transformation)
    assert rre < 0.05 and rte < 0.002


#: Real ETH pairs (scene, records of its gt.log) for the voxel comparisons: both scenes, near and far scans.
SCALE_PAIRS = (("eth_gazebo_summer", (0, 60, 120)), ("eth_wood_autumn", (10, 70)))


def _real_pairs() -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    pairs = []
    for scene, records in SCALE_PAIRS:
        listed = scene_pairs(DATA / SCANS, scene, PAIR_LIST)
        for k in records:
            p = listed[k]
            pairs.append((_scan(scene, int(p.source.rsplit("_", 1)[1])), _scan(scene, int(p.target.rsplit("_", 1)[1])), p.T_gt))
    return pairs


def _recall_at(voxel: float, pairs) -> tuple[float, list[float]]:
    """register's recall at ``voxel`` on scans first downsampled to it (as a user with scans at that spacing has them)."""
    ok, rte = [], []
    for src, tgt, T in pairs:
        src, tgt = gf.pipeline.prepare_cloud(src, voxel).points, gf.pipeline.prepare_cloud(tgt, voxel).points
        result = gf.register(src, tgt, voxel_size=voxel, viewpoint=(0, 0, 0), seed=0, num_threads=1)
        ok.append(registration_success(result, T))
        rte.append(relative_pose_errors(result.transformation, T)[1])
    return float(np.mean(ok)), rte


@pytest.mark.slow
def test_register_gives_comparable_recall_at_a_voxel_and_twice_it():
    """The default register on real ETH pairs at 5, 10 and 20 cm: the patch radius and every
    distance follow the voxel, so a user at either spacing gets a working default. Each voxel
    registers at least 4 of the 5 pairs and a voxel's recall and twice its differ by at most one pair."""
    pairs = _real_pairs()
    recall = {voxel: _recall_at(voxel, pairs)[0] for voxel in (0.05, 0.10, 0.20)}
    assert min(recall.values()) >= 0.8, recall
    for fine in (0.05, 0.10):
        assert abs(recall[fine] - recall[2 * fine]) <= 1 / len(pairs) + 1e-9, recall


@pytest.mark.slow
def test_tutorial_pipeline_registers_a_real_pair():
    src, tgt, T = _cropped_pair("eth_gazebo_summer", 0, radius=8.0)
    result = register_tutorial(src, tgt, 0.15, viewpoint=(0, 0, 0), seed=0)
    assert registration_success(result, T)
    again = register_tutorial(src, tgt, 0.15, viewpoint=(0, 0, 0), seed=0)
    np.testing.assert_array_equal(np.asarray(again.transformation), np.asarray(result.transformation))  # seeded, one thread


# --------------------------------------------------------------------------- the part, end to end
def test_eth_part_refuses_both_sensor_conditions_and_bad_counts(capsys):
    with pytest.raises(InvalidArgumentError, match="one sensor condition"):
        bench_main(["--data", str(DATA), "--parts", "eth", "--sensor", "both", "--out", "x"])
    from graphite_bench import eth

    with pytest.raises(InvalidArgumentError, match="plain_pairs"):
        eth.evaluate(data=DATA, plain_pairs=-1)
    with pytest.raises(InvalidArgumentError, match="no ETH scene"):
        eth.evaluate(data=DATA, scenes=["eth_nowhere"])


@pytest.mark.slow
def test_quick_eth_run_writes_tables_and_reads_its_cache_the_second_time(tmp_path):
    """`graphite bench --parts eth --quick` at a coarse voxel on the first pair of each scene."""
    args = ["--data", str(DATA), "--parts", "eth", "--quick", "--max-pairs", "1", "--voxel", "0.3", "--keypoints", "300",
            "--fpfh-voxels", "5", "8", "--plain-pairs", "1", "--workers", "1", "-q", "--out", str(tmp_path)]
    assert bench_main(args) == 0
    rows = list(csv.DictReader(open(tmp_path / "eth_pairs.csv")))
    assert {r["method"] for r in rows} == {"graphite", "fpfh 5 v", "fpfh 8 v", TUTORIAL} and len(rows) == 2 * 4
    assert {r["group"] for r in rows} == set(SCENES)
    saved = json.loads((tmp_path / "eth.json").read_text())
    assert saved["settings"]["voxel"] == 0.3 and saved["settings"]["thresholds"]["tau1"] == pytest.approx(0.6)
    assert saved["mean"]["graphite"]["rr"] == 1.0  # the first pairs of both lists overlap well
    for figures in saved["mean"].values():
        assert 0 <= figures["fmr"] <= 1 and 0 < figures["ceiling"] <= 1 and figures["median_s"] > 0
    text = (tmp_path / "benchmarks.md").read_text()
    assert "## eth" in text and "graphite bench --data" in text and "(best FPFH)" in text and "Mean over 2 scenes" in text
    computed = len(list((tmp_path / "cache").rglob("*.npz")))
    assert bench_main(args) == 0
    assert len(list((tmp_path / "cache").rglob("*.npz"))) == computed
    assert [r["success"] for r in csv.DictReader(open(tmp_path / "eth_pairs.csv"))] == [r["success"] for r in rows]


def test_cli_hands_the_eth_part_its_sensor_voxel_and_command(tmp_path, monkeypatch):
    from graphite_bench import eth

    seen = []

    def fake(**kwargs):
        seen.append(kwargs)
        raise RuntimeError("stop")

    monkeypatch.setattr(eth, "evaluate", fake)
    base = ["--data", str(DATA), "--parts", "eth", "--out", str(tmp_path), "-q"]
    for extra in ([], ["--sensor", "not-given"], ["--sensor-position", "0", "0", "0.25", "--voxel", "0.1", "--keypoints", "300"]):
        with pytest.raises(RuntimeError, match="stop"):
            bench_main(base + extra)
    assert [s["viewpoint"] for s in seen] == [(0.0, 0.0, 0.0), None, (0.0, 0.0, 0.25)]
    assert "voxel" not in seen[0] and "num_keypoints" not in seen[0]  # the part's own defaults
    assert seen[2]["voxel"] == 0.1 and seen[2]["num_keypoints"] == 300
    assert seen[2]["command"] == "graphite bench " + " ".join(base + ["--sensor-position", "0", "0", "0.25", "--voxel", "0.1",
                                                                     "--keypoints", "300"])
