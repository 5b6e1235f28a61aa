"""graphite bench peers: KISS-Matcher beside Open3D's tutorial and register on the validation pairs."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import DATA, data_path

from graphite_bench import cli as bench_cli
from graphite_bench import eth, peers, threedmatch
from graphite_bench.protocols import load_3dmatch_pair
from graphite_features.errors import InvalidArgumentError
from graphite_features.metrics import registration_success


def test_pairs_are_the_seeded_subsets_the_3dmatch_and_eth_parts_score():
    data_path("scans", "eth_gazebo_summer")
    jobs = peers.select_pairs(DATA, ["3DLoMatch", "ETH"], ["3dmatch_home_at", "eth_gazebo_summer", "eth_wood_autumn"], 4, 1)
    indoor = [j for j in jobs if j.list_name == "3DLoMatch"]
    assert [j.pair.name for j in indoor] == [p.name for p in threedmatch.scene_pairs(DATA / "scans", "3dmatch_home_at", "3DLoMatch", max_pairs=4)]
    assert all(j.tutorial for j in indoor)
    for scene in ("eth_gazebo_summer", "eth_wood_autumn"):
        mine = [j for j in jobs if j.pair.group == scene]
        listed = eth.subset(threedmatch.scene_pairs(DATA / "scans", scene, "ETH"), 4, eth.PAIR_SEED)
        assert [j.pair.name for j in mine] == [p.name for p in listed]
        assert [j.pair.name for j in mine if j.tutorial] == [p.name for p in eth.subset(listed, 1, eth.PAIR_SEED + 1)]
    again = peers.select_pairs(DATA, ["3DLoMatch", "ETH"], ["3dmatch_home_at", "eth_gazebo_summer", "eth_wood_autumn"], 4, 1)
    assert [(j.pair.name, j.tutorial) for j in again] == [(j.pair.name, j.tutorial) for j in jobs]
    # gt.log's record "i j" maps fragment j into i: j is the source
    i, j = indoor[0].pair.name.split(":")[1].split("_")
    assert indoor[0].pair.source.endswith(f"cloud_bin_{j}") and indoor[0].pair.target.endswith(f"cloud_bin_{i}")
    assert not any(j.tutorial for j in peers.select_pairs(DATA, ["ETH"], ["eth_wood_autumn"], 2, 0))


def test_pair_selection_refuses_unknown_lists_and_scenes_and_needs_a_scene_per_list():
    with pytest.raises(InvalidArgumentError, match="lists"):
        peers.select_pairs(DATA, ["KITTI"])
    with pytest.raises(InvalidArgumentError, match="3dmatch_nowhere"):
        peers.select_pairs(DATA, ["3DMatch"], ["3dmatch_nowhere"])
    with pytest.raises(InvalidArgumentError, match="ETH list"):
        peers.select_pairs(DATA, ["3DMatch", "ETH"], ["3dmatch_redkitchen"])


def test_rotation_puts_every_method_in_every_place_once_per_cycle():
    methods = ["a", "b", "c", "d"]
    orders = [peers.rotated(methods, n) for n in range(len(methods))]
    assert all(sorted(o) == methods for o in orders)
    for place in range(len(methods)):
        assert sorted(o[place] for o in orders) == methods
    assert peers.rotated(methods, 5) == orders[1]


def _records():
    """Two indoor scenes (3 and 1 pairs), KISS at two voxels, the tutorial on every pair but one."""
    rows = []
    pairs = [("s1", "p1"), ("s1", "p2"), ("s1", "p3"), ("s2", "q1")]
    table = {  # method -> per pair (success, seconds)
        "kiss-matcher 0.025": [(1, 1.0), (1, 1.2), (0, 1.1), (1, 0.9)],
        "kiss-matcher 0.025 + icp": [(1, 1.5), (1, 1.7), (0, 1.6), (1, 1.4)],
        "kiss-matcher 0.05": [(1, 0.2), (1, 0.3), (1, 0.2), (0, 0.1)],
        "kiss-matcher 0.05 + icp": [(1, 0.4), (1, 0.5), (1, 0.4), (0, 0.3)],
        "open3d tutorial": [(1, 4.0), (1, 5.0), (0, 6.0), None],
        "register fpfh": [(1, 2.0), (0, 2.0), (1, 2.0), (1, 2.0)],
        "register graphite": [(1, 3.0), (1, 3.0), (1, 3.0), (1, 3.0)],
    }
    for method in reversed(list(table)):  # first seen last: the tables still come in method order
        for (scene, pair), cell in zip(pairs, table[method]):
            if cell is not None:
                rows.append({"list": "3DMatch", "scene": scene, "pair": pair, "method": method, "place": 0,
                             "rre": 1.0, "rte": 0.1, "success": bool(cell[0]), "seconds": cell[1]})
    return rows


def test_summary_averages_scenes_takes_medians_over_pairs_and_ratios_against_the_best_icp_row():
    settings = peers.settings_for((0.025, 0.05))
    s = peers.summarize(_records(), {"indoor": settings["indoor"]})
    entry = s["lists"]["3DMatch"]
    assert list(entry["methods"]) == peers.method_order(settings["indoor"])
    # 0.025 + icp: s1 2/3, s2 1 -> 0.833; 0.05 + icp: s1 1, s2 0 -> 0.5
    assert s["best_kiss_voxel"] == {"indoor": 0.025}
    assert entry["reference"] == "kiss-matcher 0.025 + icp"
    ref = entry["methods"]["kiss-matcher 0.025 + icp"]
    assert ref["rr"] == pytest.approx((2 / 3 + 1) / 2) and ref["median_s"] == pytest.approx(1.55) and ref["ratio"] == 1.0
    assert ref["scenes"]["s1"] == {"rr": pytest.approx(2 / 3), "median_s": pytest.approx(1.6), "pairs": 3}
    assert entry["methods"]["register graphite"]["ratio"] == pytest.approx(3.0 / 1.55)
    tutorial = entry["methods"]["open3d tutorial"]
    assert tutorial["pairs"] == 3 and tutorial["rr"] == pytest.approx(2 / 3)  # s2 has no tutorial pair: s1 alone
    assert tutorial["ratio"] == pytest.approx(5.0 / 1.6)  # against the reference on the same three pairs
    assert tutorial["ratio_kiss"] == pytest.approx(5.0 / 1.1) and ref["ratio_kiss"] == pytest.approx(1.55 / 1.05)


def test_best_voxel_ties_go_to_kiss_alone_then_to_the_faster():
    records = [r for r in _records() if r["scene"] == "s1"]  # both ICP rows: s1 0.667 / 1.0 -> 0.05 wins outright
    assert peers.summarize(records, {"indoor": peers.settings_for((0.025, 0.05))["indoor"]})["best_kiss_voxel"]["indoor"] == 0.05
    tied = [dict(r, success=True) for r in records]
    # every row succeeds: the faster voxel (0.05) wins
    assert peers.summarize(tied, {"indoor": peers.settings_for((0.025, 0.05))["indoor"]})["best_kiss_voxel"]["indoor"] == 0.05
    slow_fine = [dict(r, seconds=r["seconds"] * (0.01 if r["method"].startswith("kiss-matcher 0.025") else 1)) for r in tied]
    assert peers.summarize(slow_fine, {"indoor": peers.settings_for((0.025, 0.05))["indoor"]})["best_kiss_voxel"]["indoor"] == 0.025


def test_markdown_shows_each_list_s_recall_time_and_ratio_and_marks_the_best_voxel():
    settings = peers.settings_for((0.025, 0.05))
    result = {"summary": peers.summarize(_records(), {"indoor": settings["indoor"]}), "machine": "a machine", "wall_s": 12.0,
              "settings": {"pairs": 3, "pair_counts": {"3DMatch": 4}, "eth_tutorial_pairs": 2, "threads": None,
                           "settings": {"indoor": vars(settings["indoor"])}, "kiss_matcher": "1.0.2", "graphite_features": "x",
                           "command": "graphite bench peers --pairs 3", "load": {"before": 0.5, "after": 1.5}}}
    text = peers.markdown(result)
    assert "Command: `graphite bench peers --pairs 3`" in text and "1.0.2" in text and "0.50 at the start" in text
    assert "| KISS-Matcher + ICP, best voxel | 83.3 | 1.55 | 1.00 | 1.48 |" in text
    assert "| `register`, Graphite | 100.0 | 3.00 | 1.94 | 2.86 |" in text
    assert "| kiss-matcher 0.025 + icp (best voxel) | 4 | 83.3 | 66.7 | 100.0 | 1.55 | 1.60 | 1.40 | 1.00 | 1.48 |" in text
    assert "| kiss-matcher 0.05 + icp | 4 |" in text
    assert "| open3d tutorial | 3 | 66.7 | 66.7 | — | 5.00 | 5.00 | — | 3.12 | 4.55 |" in text


def test_the_peers_tool_is_reached_through_graphite_bench_and_refuses_bad_counts(capsys):
    assert bench_cli.TOOLS["peers"] == "peers"
    for argv in (["--pairs", "0"], ["--kiss-voxels", "0"], ["--threads", "0"], ["--eth-tutorial-pairs", "-1"]):
        with pytest.raises(SystemExit) as err:
            bench_cli.main(["peers", "--data", str(DATA), *argv])
        assert err.value.code == 2, argv
    assert "must be" in capsys.readouterr().err


def test_kiss_matcher_s_solution_maps_the_source_into_the_target():
    pytest.importorskip("kiss_matcher")
    src, ref, gt = load_3dmatch_pair(data_path("scans", "3dmatch_pair"))
    T, valid = peers.kiss_matcher_pose(src, ref, 0.05)
    assert valid and registration_success(T, gt) and not registration_success(np.linalg.inv(T), gt)
    refined = peers.refine_after(src, ref, T, 0.025)
    assert registration_success(refined, gt, rre_deg=5.0, rte=0.1)


@pytest.mark.slow
def test_one_pair_run_writes_every_method_s_row_and_its_tables_redraw_from_the_files(tmp_path, capsys):
    pytest.importorskip("kiss_matcher")
    data_path("scans", "3dmatch_redkitchen")
    peers.evaluate(DATA, tmp_path, lists=["3DMatch"], scenes=["3dmatch_redkitchen"], pairs=1, kiss_voxels=[0.05], warm_up=False,
                   command="graphite bench peers --pairs 1", log=lambda msg: None)
    saved = json.loads((tmp_path / "peers.json").read_text())
    methods = saved["summary"]["lists"]["3DMatch"]["methods"]
    assert list(methods) == ["kiss-matcher 0.05", "kiss-matcher 0.05 + icp", "open3d tutorial", "register fpfh", "register graphite"]
    assert all(m["pairs"] == 1 and m["median_s"] > 0 for m in methods.values())
    assert methods["kiss-matcher 0.05 + icp"]["ratio"] == 1.0
    assert saved["settings"]["command"] == "graphite bench peers --pairs 1" and saved["settings"]["pair_counts"] == {"3DMatch": 1}
    assert "| `register`, Graphite |" in (tmp_path / "peers.md").read_text()
    assert len((tmp_path / "peers_pairs.csv").read_text().splitlines()) == 1 + 5
    assert peers.read_outputs(tmp_path)["summary"]["lists"]["3DMatch"]["methods"]["register fpfh"]["median_s"] == pytest.approx(
        methods["register fpfh"]["median_s"], rel=1e-5)
    assert peers.main(["--tables-from", str(tmp_path)]) == 0
    assert "| `register`, Graphite |" in capsys.readouterr().out
