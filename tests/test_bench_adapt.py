"""The adaptation benchmark's pieces: variants, ground-truth chaining, pseudo-pose precision, its tables."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import data_path

from graphite_bench import adaptation as bench
from graphite_bench.threedmatch import read_gt_log
from graphite_features.adapt.pseudo import PairPose, PoseGraph
from graphite_features.errors import InvalidArgumentError


def test_variants_parse_and_refuse_unknown_signals():
    from graphite_features.adapt import DEFAULT_SIGNALS

    assert bench.parse_variants(None) == {"default": DEFAULT_SIGNALS}
    assert bench.parse_variants(["v=views", "all=views,poses,distill"]) == {"v": ("views",), "all": ("views", "poses", "distill")}
    for bad in (["v=views,magic"], ["=views"], ["v=views", "v=poses"], ["graphite-scans=views"]):
        with pytest.raises(InvalidArgumentError):
            bench.parse_variants(bad)


def test_chained_ground_truth_gives_the_listed_poses_and_judges_pseudo_poses():
    scene = data_path("scans", "3dmatch_hotel_umd1")
    truth = bench.scene_poses(scene.parents[1], scene.name)
    records = read_gt_log(scene / "3DMatch" / "gt.log")[:5]
    for i, j, T in records:
        np.testing.assert_allclose(truth(i, j), T, atol=1e-6)
    (i, j, T), wrong = records[0], np.eye(4)
    wrong[:3, 3] = 1.0
    graph = PoseGraph(60, {(i, j): PairPose(i, j, T, 30, 100, 0.5), (records[1][0], records[1][1]): PairPose(0, 0, wrong, 30, 100, 0.5)},
                      {(i, j), (records[1][0], records[1][1])})
    assert bench.pose_precision(graph, truth) == {"confirmed": 2, "judged": 2, "correct": 1}


def test_tables_show_every_method_and_the_shipped_row():
    figures = {"fmr": 0.8, "inlier_ratio": 0.14, "rr": 0.85, "pairs": 10, "register_rr": 0.9}
    scores = {bench.BASE: {lst: dict(figures) for lst in ("3DMatch", "3DLoMatch")},
              "all": {lst: {**figures, "fmr": 0.9} for lst in ("3DMatch", "3DLoMatch")}}
    check = {"confirmed": 3, "pairs": 4, "inlier_ratio": 0.2, "match_recall": 0.9}
    record = {"minutes": 12.0, "cpu_minutes": 5.0, "steps": 1200, "improved": False, "before": check, "after": check,
              "precision": {"base": {"correct": 9, "judged": 10}, "final": {"correct": 10, "judged": 10}}}
    rows = {"3dmatch_x": {"scores": scores, "records": {"all": record}}}
    mean = bench.mean_table(rows, None)
    assert "| all | 90.0 |" in mean and "| all, as shipped | 80.0 |" in mean  # refused by its check: the base ships
    per = bench.scene_table(rows, None)
    assert "refused" in per and "9/10 -> 10/10" in per and "1200 steps" in per


def test_eth_table_has_each_scene_the_mean_and_the_adaptation():
    figures = {"pairs": 30, "rr": 0.9, "rr_strict": 0.8, "fmr": 0.5, "inlier_ratio": 0.06, "median_s": 8.0}
    check = {"confirmed": 3, "pairs": 4, "inlier_ratio": 0.2, "match_recall": 0.9}
    record = {"minutes": 9.0, "cpu_minutes": 5.0, "steps": 1200, "improved": True, "before": check, "after": {**check, "inlier_ratio": 0.25},
              "precision": {"base": {"correct": 9, "judged": 10}, "final": {"correct": 10, "judged": 10}}}
    rows = {scene: {"scores": {bench.ETH_START: dict(figures), "default": {**figures, "rr": rr}, "fpfh 12 v": {**figures, "rr": 0.7}},
                    "records": {"default": record}} for scene, rr in (("eth_a", 1.0), ("eth_b", 0.8))}
    text = bench.eth_table(rows)
    assert "| a | default | 30 | 100.0 |" in text and "| b | default | 30 | 80.0 |" in text
    assert "| mean | default | 60 | 90.0 |" in text and "| mean | fpfh 12 v | 60 | 70.0 |" in text
    assert "20.0 -> 25.0 (kept)" in text and "9/10 -> 10/10" in text


def test_zero_ransac_pairs_skip_the_harness_ransac(monkeypatch):
    seen = []

    def fake_evaluate(**kwargs):
        seen.append(kwargs)
        per = {lst: {"graphite graphite-scans": {"fmr": 0.8, "inlier_ratio": 0.1, "pairs": 5},
                     "graphite m": {"fmr": 0.9, "inlier_ratio": 0.2, "pairs": 5}} for lst in ("3DMatch", "3DLoMatch")}
        return {"conditions": {"given": {"scenes": {"s": per}}}}

    monkeypatch.setattr(bench, "evaluate", fake_evaluate)
    scores = bench.score_3dmatch(None, "s", {bench.BASE: None, "m": "m.pt"}, out=None, cache="c", ransac_pairs=0, workers=1, log=print)
    assert seen[0]["register"] is False and seen[0]["ransac_pairs"] is None
    assert scores["m"]["3DMatch"]["fmr"] == 0.9 and scores["m"]["3DMatch"]["rr"] is None
    bench.score_3dmatch(None, "s", {bench.BASE: None, "m": "m.pt"}, out=None, cache="c", ransac_pairs=50, workers=1, log=print)
    assert seen[1]["register"] is True and seen[1]["ransac_pairs"] == 50
    args = bench.build_parser("x").parse_args(["--protocol", "eth"])
    assert args.eth_pairs == 30 and args.eth_fpfh_voxels == [12.0]
