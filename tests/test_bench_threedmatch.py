"""The real-scan benchmark (graphite_bench.threedmatch / dragon): gt.log convention, the pair
metrics on hand-made pairs with known answers, the descriptor cache, and a --quick CLI run."""

from __future__ import annotations

import csv
import json

import numpy as np
import open3d as o3d
import pytest
from conftest import DATA, data_path, rigid
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

import graphite_features as gf
from graphite_bench.descriptors import DescriptorCache, FpfhMethod, GraphiteMethod
from graphite_bench.dragon import read_poses
from graphite_bench.pair_protocol import RansacSettings, Thresholds, match_pair, nearest_matches, pose_errors, ransac_pose, registration_fields, summarize
from graphite_bench.realscan import draw_keypoints, summary_table
from graphite_bench.threedmatch import _scene_mean_key, evaluate, find_scenes, load_pairs, mean_table, read_gt_log, scene_mean
from graphite_features.cli import main
from graphite_features.errors import InvalidArgumentError
from graphite_features.matching import match
from graphite_features.network import GraphiteNet

TH = Thresholds()


def _apply(T, pts):
    return pts @ T[:3, :3].T + T[:3, 3]


# --------------------------------------------------------------------------- gt.log
def test_read_gt_log_parses_records(tmp_path):
    T = rigid(5)
    text = "3\t 7\t 60\n" + "\n".join(" ".join(f"{v:.9e}" for v in row) for row in T) + "\n"
    (tmp_path / "gt.log").write_text(text + text.replace("3\t 7", "4\t 9"))
    (i, j, A), (k, m, B) = read_gt_log(tmp_path / "gt.log")
    assert (i, j, k, m) == (3, 7, 4, 9)
    np.testing.assert_allclose(A, T, atol=1e-8)
    np.testing.assert_allclose(B, T, atol=1e-8)


def test_read_gt_log_rejects_malformed(tmp_path):
    (tmp_path / "gt.log").write_text("0 1 60\n1 0 0 0\n0 1 0 0\n")
    with pytest.raises(InvalidArgumentError, match="5 lines"):
        read_gt_log(tmp_path / "gt.log")
    with pytest.raises(InvalidArgumentError, match="does not exist"):
        read_gt_log(tmp_path / "missing.log")


def test_gt_log_maps_fragment_j_into_fragment_i():
    """On the real data the stated convention overlaps far better than its inverse."""
    scene = data_path("scans", "3dmatch_redkitchen")
    pairs = load_pairs(scene, "3DMatch")
    assert len(pairs) == 506 and len(load_pairs(scene, "3DLoMatch")) == 525
    p = pairs[0]
    assert (p.source, p.target, p.name) == ("cloud_bin_1", "cloud_bin_0", "0_1")
    src = np.load(scene / f"{p.source}.npy").astype(np.float64)
    tree = cKDTree(np.load(scene / f"{p.target}.npy"))
    near = lambda T: float(np.mean(tree.query(_apply(T, src))[0] < 0.05))  # noqa: E731
    assert near(p.T_gt) > 0.6 and near(np.linalg.inv(p.T_gt)) < 0.3


def test_pair_subset_is_seeded_and_in_file_order():
    scene = data_path("scans", "3dmatch_redkitchen")
    every = [p.name for p in load_pairs(scene, "3DLoMatch")]
    some = [p.name for p in load_pairs(scene, "3DLoMatch", max_pairs=40)]
    assert len(some) == 40 and len(set(some)) == 40
    assert some == [p.name for p in load_pairs(scene, "3DLoMatch", max_pairs=40)]
    assert some == [n for n in every if n in set(some)]


# --------------------------------------------------------------------------- hand-made pair
def _hand_made_pair():
    """10 target points 1 m apart; the source is the same points moved by inv(T).

    Sources 0-5 carry their target's descriptor; sources 6-9 a descriptor next to target 0's,
    so their nearest target is 0 (wrong, more than tau1 away) and target 0 prefers source 0.
    """
    tgt = np.stack(np.meshgrid(np.arange(5.0), np.arange(2.0), [0.0]), -1).reshape(-1, 3)
    T = rigid(2, translation=(0.5, 0.2, -0.3))
    src = _apply(np.linalg.inv(T), tgt)
    tgt_desc = np.eye(10, dtype=np.float32)
    src_desc = tgt_desc.copy()
    src_desc[6:] = tgt_desc[0] + 0.1 * np.eye(10, dtype=np.float32)[6:]
    return src, tgt, src_desc, tgt_desc, T


def test_inlier_ratio_plain_and_mutual_on_hand_made_pair():
    src, tgt, src_desc, tgt_desc, T = _hand_made_pair()
    r = match_pair(src, tgt, src_desc, tgt_desc, T, TH.tau1)
    assert r["matches"] == 10 and r["inlier_ratio"] == pytest.approx(0.6)
    assert r["matches_mutual"] == 6 and r["inlier_ratio_mutual"] == pytest.approx(1.0)
    np.testing.assert_array_equal(r["corres"][:, 1], [0, 1, 2, 3, 4, 5, 0, 0, 0, 0])


def test_nearest_matches_equal_the_sdk_matcher():
    rng = np.random.default_rng(0)
    a, b = rng.random((700, 33)).astype(np.float32), rng.random((500, 33)).astype(np.float32)
    plain, mutual = nearest_matches(a, b)
    np.testing.assert_array_equal(plain, match(a, b, mutual=False))
    np.testing.assert_array_equal(mutual, match(a, b, mutual=True))


def test_feature_match_recall_and_means():
    records = [{"inlier_ratio": v, "inlier_ratio_mutual": v / 2, "matches_mutual": 10} for v in (0.6, 0.04, 0.05, 0.0)]
    s = summarize(records, TH)
    assert s["pairs"] == 4 and s["fmr"] == 0.5 and s["fmr_mutual"] == 0.25  # plain: 0.6 and 0.05 pass; mutual: only 0.3
    assert s["inlier_ratio"] == pytest.approx(0.1725)
    assert "rr" not in s  # no poses estimated


def test_registration_success_thresholds():
    T = rigid(4)
    turn = lambda deg: np.vstack([np.hstack([Rotation.from_euler("z", deg, degrees=True).as_matrix(), np.zeros((3, 1))]), [0, 0, 0, 1]])  # noqa: E731
    shift = lambda d: np.vstack([np.hstack([np.eye(3), [[d], [0], [0]]]), [0, 0, 0, 1]])  # noqa: E731
    assert pose_errors(T, T, TH)["success"]
    e = pose_errors(T @ turn(14.0), T, TH)
    assert e["success"] and e["rre"] == pytest.approx(14.0)
    assert not pose_errors(T @ turn(16.0), T, TH)["success"]
    assert pose_errors(shift(0.29) @ T, T, TH)["success"]
    e = pose_errors(shift(0.31) @ T, T, TH)
    assert not e["success"] and e["rte"] == pytest.approx(0.31)
    records = [{"inlier_ratio": 0.1, "inlier_ratio_mutual": 0.1, "matches_mutual": 1, **pose_errors(M, T, TH)}
               for M in (T, T @ turn(20.0), shift(0.1) @ T, shift(1.0) @ T)]
    s = summarize(records, TH)
    assert s["rr"] == 0.5 and s["median_rte"] == pytest.approx(0.05)


def test_ransac_recovers_the_pose_from_70_percent_correct_matches():
    rng = np.random.default_rng(3)
    tgt = rng.uniform(-1, 1, (200, 3))
    T = rigid(7, translation=(0.4, -0.2, 0.1))
    src = _apply(np.linalg.inv(T), tgt)
    corres = np.stack([np.arange(200), np.arange(200)], 1)
    wrong = rng.choice(200, 60, replace=False)
    corres[wrong, 1] = rng.integers(0, 200, 60)
    est = ransac_pose(src, tgt, corres, 0.05, RansacSettings(max_iteration=5000))
    e = pose_errors(est, T, TH)
    assert e["rre"] < 0.5 and e["rte"] < 0.01
    np.testing.assert_array_equal(est, ransac_pose(src, tgt, corres, 0.05, RansacSettings(max_iteration=5000)))  # seeded


def test_mutual_registration_uses_the_mutual_matches_and_falls_back_to_plain():
    rng = np.random.default_rng(5)
    tgt = rng.uniform(-1, 1, (200, 3))
    T = rigid(11, translation=(0.3, 0.1, -0.2))
    src = _apply(np.linalg.inv(T), tgt)
    right = np.stack([np.arange(200), np.arange(200)], 1).astype(np.int32)
    wrong = np.stack([np.arange(200), (np.arange(200) * 7 + 13) % 200], 1).astype(np.int32)  # no correct match
    settings = RansacSettings(max_iteration=2000, mutual=True)
    f = registration_fields(src, tgt, {"corres": right, "corres_mutual": wrong}, T, TH, settings)
    assert f["success"] and not f["success_mutual"] and {"rre_mutual", "rte_mutual"} <= set(f)
    f = registration_fields(src, tgt, {"corres": wrong, "corres_mutual": right}, T, TH, settings)
    assert not f["success"] and f["success_mutual"]
    # fewer than 3 mutual matches: register falls back to the plain ones, and so does the protocol
    f = registration_fields(src, tgt, {"corres": right, "corres_mutual": wrong[:2]}, T, TH, settings)
    assert f["success_mutual"]
    plain_only = registration_fields(src, tgt, {"corres": right, "corres_mutual": wrong}, T, TH, RansacSettings(max_iteration=2000))
    assert plain_only["success"] and not any(k.endswith("_mutual") for k in plain_only)


def test_mutual_registration_recall_is_summarised_and_averaged_beside_rr():
    row = {"inlier_ratio": 0.1, "inlier_ratio_mutual": 0.1, "matches_mutual": 1, "rre": 1.0, "rte": 0.1}
    records = [{**row, "success": True, "success_mutual": False}, {**row, "success": False, "success_mutual": True},
               {**row, "success": True, "success_mutual": True}, {"inlier_ratio": 0.0, "inlier_ratio_mutual": 0.0, "matches_mutual": 1}]
    s = summarize(records, TH)
    assert s["rr"] == pytest.approx(2 / 3) and s["rr_mutual"] == pytest.approx(2 / 3) and s["rr_pairs"] == 3
    assert "rr_mutual" not in summarize([{k: v for k, v in r.items() if k != "success_mutual"} for r in records], TH)
    big = {"pairs": 300, "fmr": 0.9, "fmr_mutual": 0.9, "inlier_ratio": 0.2, "inlier_ratio_mutual": 0.3, "matches_mutual": 10,
           "rr": 0.9, "rr_pairs": 50, "rr_mutual": 0.8}
    small = {**big, "rr_pairs": 20, "rr_mutual": 0.4}
    m = scene_mean([big, small])
    assert m["rr_mutual"] == pytest.approx(0.6)
    assert m["rr_mutual_se"] == pytest.approx(np.sqrt(0.8 * 0.2 / 50 + 0.4 * 0.6 / 20) / 2)
    with_column = mean_table({"3DMatch": {"graphite": {**m, "method": "graphite"}}})
    assert "RR mutual %" in with_column and "| 60.0 +- " in with_column
    plain = {k: v for k, v in m.items() if not k.startswith("rr_mutual")}
    assert "RR mutual" not in mean_table({"3DMatch": {"graphite": {**plain, "method": "graphite"}}})
    scene = summary_table({"summary": {"3DMatch": {"graphite": {**s, "method": "graphite"}}}})
    assert scene.splitlines()[0].endswith("RR mutual % |") and scene.splitlines()[2].endswith("| 66.7 |")
    plain_scene = {k: v for k, v in s.items() if k != "rr_mutual"}
    assert "RR mutual" not in summary_table({"summary": {"3DMatch": {"graphite": {**plain_scene, "method": "graphite"}}}})


def test_ransac_mutual_needs_ransac(capsys):
    assert main(["bench", "--data", str(DATA), "--parts", "3dmatch", "--ransac-mutual", "--no-ransac"]) == 1
    assert "--ransac-mutual" in capsys.readouterr().err


# --------------------------------------------------------------------------- keypoints, methods, cache
def test_keypoint_draw_is_fixed_sorted_and_distinct():
    a = draw_keypoints(20_000, 5000, 0, 7)
    np.testing.assert_array_equal(a, draw_keypoints(20_000, 5000, 0, 7))
    assert len(a) == 5000 and np.all(np.diff(a) > 0)
    assert not np.array_equal(a, draw_keypoints(20_000, 5000, 0, 8))
    assert len(draw_keypoints(300, 5000, 0, 7)) == 300


@pytest.fixture(scope="module")
def box_cloud(duck_cloud) -> np.ndarray:
    return np.ascontiguousarray(duck_cloud[:, :3])


def test_fpfh_rows_follow_the_keypoints(box_cloud):
    """Open3D returns indexed FPFH rows in ascending index order; sorted keypoints keep them aligned."""
    kp = draw_keypoints(len(box_cloud), 200, 0, 1)
    m = FpfhMethod(radius=0.15, normal_radius=0.06)
    desc = m.describe(box_cloud, kp)
    pcd = gf.io.conversion.to_legacy_point_cloud(box_cloud, gf.io.conversion.estimate_normals(box_cloud, radius=0.06, max_nn=30))
    full = np.asarray(o3d.pipelines.registration.compute_fpfh_feature(
        pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=0.15, max_nn=100)).data).T
    np.testing.assert_allclose(desc, full[kp], rtol=1e-5, atol=1e-4)


def test_cache_second_run_reads(tmp_path, box_cloud):
    kp = draw_keypoints(len(box_cloud), 100, 0, 1)
    m = FpfhMethod(radius=0.15, normal_radius=0.06)
    first = DescriptorCache(tmp_path)
    d1, s1 = first.get(m, box_cloud, kp)
    assert (first.hits, first.misses) == (0, 1) and len(list(tmp_path.rglob("*.npz"))) == 1
    second = DescriptorCache(tmp_path)
    d2, s2 = second.get(m, box_cloud, kp)
    assert (second.hits, second.misses) == (1, 0)
    np.testing.assert_array_equal(d1, d2)
    assert s2 == s1  # the time of the original computation travels with the descriptors
    second.get(FpfhMethod(radius=0.2, normal_radius=0.06), box_cloud, kp)
    second.get(m, box_cloud, kp[:50])
    assert second.misses == 2  # another parameter or other keypoints: computed afresh


def test_graphite_cache_key_follows_the_weights(random_net):
    import torch

    torch.manual_seed(99)
    other = GraphiteNet().eval()
    a = GraphiteMethod(gf.GraphiteExtractor(weights=random_net)).key()
    assert a == GraphiteMethod(gf.GraphiteExtractor(weights=random_net)).key()
    assert a["weights_sha256"] != GraphiteMethod(gf.GraphiteExtractor(weights=other)).key()["weights_sha256"]
    assert a != GraphiteMethod(gf.GraphiteExtractor(weights=random_net, patch_radius=0.2)).key()


def test_cache_composes_several_radii_from_each_radius_entry(tmp_path, box_cloud):
    """A several-radius method is read as its radii's one-radius entries side by side: what the
    extractor computes describing them together (one thread: the same float rounding)."""
    kp = draw_keypoints(len(box_cloud), 60, 0, 1)
    ext = gf.GraphiteExtractor(weights="graphite-scans", voxel_size=0.01, viewpoint=(0, 0, 2), num_threads=1)
    three = GraphiteMethod(ext.replace(radius_scales=(1.0, 0.75, 0.5)))
    cache = DescriptorCache(tmp_path)
    desc, seconds = cache.get(three, box_cloud, kp)
    assert desc.dtype == np.float32 and desc.shape == (60, 96) and seconds > 0
    np.testing.assert_array_equal(desc, three.describe(box_cloud, kp))
    assert cache.misses == 3 and len(list(tmp_path.rglob("*.npz"))) == 3  # one entry per radius
    again = DescriptorCache(tmp_path)
    two = again.get(GraphiteMethod(ext.replace(radius_scales=(1.0, 0.5))), box_cloud, kp)[0]
    assert (again.hits, again.misses) == (2, 0)  # another set of the same radii: read, not computed
    np.testing.assert_allclose(two * np.sqrt(2), np.hstack([desc[:, :32], desc[:, 64:]]) * np.sqrt(3), atol=1e-6)
    assert GraphiteMethod(ext).radius_parts() == []


def test_dragon_poses_parse():
    poses = read_poses(data_path("scans", "dragon_range", "poses.txt"))
    assert len(poses) == 15
    for T in poses.values():
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-5)


# --------------------------------------------------------------------------- scenes and means
def test_find_scenes_lists_the_3dmatch_folders_with_both_lists(tmp_path):
    assert find_scenes(DATA) == ["3dmatch_home_at", "3dmatch_hotel_umd1", "3dmatch_redkitchen"]
    for name, lists in (("3dmatch_a", ("3DMatch", "3DLoMatch")), ("3dmatch_b", ("3DMatch",)), ("dragon", ("3DMatch", "3DLoMatch"))):
        for lst in lists:
            (tmp_path / "scans" / name / lst).mkdir(parents=True)
            (tmp_path / "scans" / name / lst / "gt.log").write_text("")
    assert find_scenes(tmp_path) == ["3dmatch_a"]
    assert find_scenes(tmp_path / "nothing") == []
    with pytest.raises(InvalidArgumentError, match="no 3DMatch scene folder"):
        evaluate(data=DATA, scenes=["3dmatch_nowhere"], methods=("fpfh",))


def test_scene_mean_averages_scenes_not_pairs():
    big = {"pairs": 300, "fmr": 0.9, "fmr_mutual": 0.9, "inlier_ratio": 0.2, "inlier_ratio_mutual": 0.3, "matches_mutual": 10,
           "rr": 0.9, "rr_pairs": 50}
    small = {**big, "pairs": 100, "fmr": 0.5, "rr": 0.5}
    m = scene_mean([big, small])
    assert m["fmr"] == pytest.approx(0.7) and m["rr"] == pytest.approx(0.7) and m["pairs"] == 400 and m["rr_pairs"] == 100
    assert m["fmr_se"] == pytest.approx(np.sqrt(0.9 * 0.1 / 300 + 0.5 * 0.5 / 100) / 2)
    assert "rr" not in scene_mean([big, {k: v for k, v in small.items() if k not in ("rr", "rr_pairs")}])


def test_registration_recall_over_the_registered_subset_only():
    records = [{"inlier_ratio": 0.1, "inlier_ratio_mutual": 0.1, "matches_mutual": 1, "success": s, "rre": 1.0, "rte": 0.1}
               for s in (True, False)] + [{"inlier_ratio": 0.0, "inlier_ratio_mutual": 0.0, "matches_mutual": 1}] * 2
    s = summarize(records, TH)
    assert s["pairs"] == 4 and s["fmr"] == 0.5 and s["rr"] == 0.5 and s["rr_pairs"] == 2


def test_fpfh_radius_is_chosen_by_the_mean_over_scenes():
    # radius a: 100 % on a big scene, 0 % on a small one (pooled 91 %); radius b: 60 % on both
    rows_a = [{"group": "big", "inlier_ratio": 1.0} for _ in range(100)] + [{"group": "small", "inlier_ratio": 0.0} for _ in range(10)]
    rows_b = [{"group": g, "inlier_ratio": 1.0 if k % 5 < 3 else 0.0} for g, n in (("big", 100), ("small", 10)) for k in range(n)]
    for rows in (rows_a, rows_b):
        for r in rows:
            r.update(inlier_ratio_mutual=r["inlier_ratio"], matches_mutual=1)
    assert _scene_mean_key(rows_a, TH)[0] == pytest.approx(0.5) and _scene_mean_key(rows_b, TH)[0] == pytest.approx(0.6)


# --------------------------------------------------------------------------- CLI
@pytest.mark.slow
def test_quick_3dmatch_cli_run(tmp_path):
    """`graphite bench --parts 3dmatch --quick` on the real fragments writes the tables, CSV and JSON."""
    data_path("scans", "3dmatch_redkitchen")
    args = ["bench", "--data", str(DATA), "--parts", "3dmatch", "--quick", "--keypoints", "500", "--fpfh-radii", "0.1", "0.15",
            "--workers", "1", "-q", "--out", str(tmp_path), "--sensor", "given"]
    assert main(args) == 0
    rows = list(csv.DictReader(open(tmp_path / "3dmatch_pairs.csv")))
    assert len(rows) == 5 * 3 + 1 * 2  # 3DMatch: Graphite + 2 FPFH radii; 3DLoMatch: Graphite + the chosen FPFH
    assert {r["sensor"] for r in rows} == {"given"} and {r["group"] for r in rows} == {"3dmatch_redkitchen"}
    best = json.loads((tmp_path / "3dmatch.json").read_text())["fpfh_best_radius"]
    assert {r["method"] for r in rows if r["benchmark"] == "3DLoMatch"} == {"graphite", f"fpfh r={best:g}"}
    summary = json.loads((tmp_path / "3dmatch.json").read_text())["summary"]
    for name in ("3DMatch", "3DLoMatch"):
        for method in ("graphite", "fpfh"):
            s = summary[name][method]
            assert 0 <= s["fmr"] <= 1 and 0 <= s["inlier_ratio"] <= 1 and 0 <= s["rr"] <= 1
    text = (tmp_path / "benchmarks.md").read_text()
    assert "## 3dmatch" in text and "FPFH radius sweep" in text and "Sensor given: mean over 1 scenes" in text
    assert len(list((tmp_path / "cache").rglob("*.npz"))) == 4 * 3
    assert main(args) == 0  # the second run reads every descriptor from the cache
    assert len(list((tmp_path / "cache").rglob("*.npz"))) == 4 * 3
    assert list(csv.DictReader(open(tmp_path / "3dmatch_pairs.csv"))) == rows
    # --no-ransac: the same feature-matching figures from the cache, no registration recall
    assert main(args + ["--no-ransac"]) == 0
    quick = json.loads((tmp_path / "3dmatch.json").read_text())["summary"]
    for name in ("3DMatch", "3DLoMatch"):
        for method in ("graphite", "fpfh"):
            assert "rr" not in quick[name][method]
            assert quick[name][method]["fmr"] == summary[name][method]["fmr"]
    assert len(list((tmp_path / "cache").rglob("*.npz"))) == 4 * 3


@pytest.mark.slow
def test_a_model_beside_itself_with_two_radii(tmp_path, capsys):
    """`--radius-scales`: one entry per model, so one network runs with one radius and with two in one run."""
    data_path("scans", "3dmatch_redkitchen")
    args = ["bench", "--data", str(DATA), "--parts", "3dmatch", "--quick", "--keypoints", "300", "--fpfh-radii", "0.3",
            "--workers", "1", "-q", "--out", str(tmp_path), "--sensor", "given", "--no-ransac", "--no-cache",
            "--weights", "graphite-scans", "graphite-scans", "--radius-scales", "1", "1,0.75"]
    assert main(args) == 0
    result = json.loads((tmp_path / "3dmatch.json").read_text())
    assert result["settings"]["radius_scales"] == [[1.0], [1.0, 0.75]]
    summary = result["summary"]["3DMatch"]
    assert {"graphite graphite-scans", "graphite graphite-scans radii 1+0.75"} <= set(summary)
    one, two = summary["graphite graphite-scans"], summary["graphite graphite-scans radii 1+0.75"]
    assert one["inlier_ratio"] != two["inlier_ratio"]
    capsys.readouterr()
    assert main(args[:-1]) != 0
    assert "one entry per --weights model" in capsys.readouterr().err
    assert main(args[:-1] + ["1;0.75"]) != 0
    assert "comma-separated numbers" in capsys.readouterr().err


@pytest.mark.slow
def test_dragon_with_two_radii_describes_both():
    from graphite_bench import dragon

    data_path("scans", "dragon_range")
    quiet = dict(quick=True, methods=("graphite",), cache=None, progress=False, log=lambda message: None, workers=1)
    one = dragon.evaluate("graphite-scans", DATA, **quiet)
    two = dragon.evaluate("graphite-scans", DATA, radius_scales=(1.0, 0.75), **quiet)
    assert one["settings"]["radius_scales"] == [1.0] and two["settings"]["radius_scales"] == [1.0, 0.75]
    a, b = one["summary"]["dragon"]["graphite"], two["summary"]["dragon"]["graphite"]
    assert 0 <= b["fmr"] <= 1 and a["inlier_ratio"] != b["inlier_ratio"]


def test_fpfh_with_a_viewpoint_orients_normals_towards_it(box_cloud, monkeypatch):
    kp = draw_keypoints(len(box_cloud), 100, 0, 1)
    seen = []
    real = o3d.pipelines.registration.compute_fpfh_feature

    def spy(pcd, param, **kw):
        seen.append(np.asarray(pcd.normals).copy())
        return real(pcd, param, **kw)

    monkeypatch.setattr(o3d.pipelines.registration, "compute_fpfh_feature", spy)
    viewpoint = (0.1, 0.2, 3.0)
    plain = FpfhMethod(radius=0.15, normal_radius=0.06)
    facing = FpfhMethod(radius=0.15, normal_radius=0.06, viewpoint=viewpoint)
    plain.describe(box_cloud, kp), facing.describe(box_cloud, kp)
    assert (np.einsum("ij,ij->i", np.asarray(viewpoint) - box_cloud, seen[1]) >= 0).all()
    np.testing.assert_allclose(np.abs(seen[0]), np.abs(seen[1]))  # only signs change
    assert plain.key() != facing.key()  # cached apart


def _tiny_scene(root, name, pairs):
    """A scene folder with redkitchen's fragments 0-2 (every third point) and ``pairs`` of its 3DMatch list in both lists."""
    src = data_path("scans", "3dmatch_redkitchen")
    folder = root / "scans" / name
    records = {(i, j): T for i, j, T in read_gt_log(src / "3DMatch" / "gt.log")}
    for lst in ("3DMatch", "3DLoMatch"):
        (folder / lst).mkdir(parents=True)
        text = "".join(f"{i}\t {j}\t 60\n" + "\n".join(" ".join(f"{v:.9e}" for v in row) for row in records[i, j]) + "\n"
                       for i, j in pairs)
        (folder / lst / "gt.log").write_text(text)
    for k in range(3):
        np.save(folder / f"cloud_bin_{k}.npy", np.load(src / f"cloud_bin_{k}.npy")[::3])


@pytest.mark.slow
def test_harness_reports_each_scene_and_their_mean_with_and_without_the_sensor(tmp_path):
    _tiny_scene(tmp_path, "3dmatch_a", [(0, 1), (0, 2)])
    _tiny_scene(tmp_path, "3dmatch_b", [(0, 1)])
    r = evaluate(["graphite-objects"], tmp_path, tmp_path / "out", viewpoint="both", num_keypoints=300, fpfh_radii=(0.25, 0.3),
                 ransac_pairs=1, workers=1, progress=False, log=lambda m: None, ransac_mutual=True)
    assert list(r["conditions"]) == ["given", "not given"]
    for c in r["conditions"].values():
        a, b = (c["scenes"][s]["3DMatch"] for s in ("3dmatch_a", "3dmatch_b"))
        mean = c["mean"]["3DMatch"]
        for label in ("graphite", "fpfh"):
            assert (a[label]["pairs"], b[label]["pairs"], mean[label]["pairs"]) == (2, 1, 3)
            assert mean[label]["fmr"] == pytest.approx((a[label]["fmr"] + b[label]["fmr"]) / 2)
            assert (a[label]["rr_pairs"], b[label]["rr_pairs"]) == (1, 1)  # RANSAC on one pair per list and scene
            assert 0 <= mean[label]["rr_mutual"] <= 1  # and again from its mutual matches
        assert set(c["sweep"]) == {"fpfh r=0.25", "fpfh r=0.3"} and set(c["sweep"]["fpfh r=0.25"]) == {"mean", "3dmatch_a", "3dmatch_b"}
    rows = list(csv.DictReader(open(tmp_path / "out" / "3dmatch_pairs.csv")))
    assert {r["sensor"] for r in rows} == {"given", "not given"} and {r["group"] for r in rows} == {"3dmatch_a", "3dmatch_b"}
    text = (tmp_path / "out" / "3dmatch.md").read_text()
    assert "Sensor given: mean over 2 scenes" in text and "Sensor not given: mean over 2 scenes" in text and "RR mutual %" in text
    # given and not given describe differently (the FPFH normals and the Graphite frames face the sensor or not)
    g, n = (r["conditions"][c]["scenes"]["3dmatch_a"]["3DMatch"]["fpfh"]["inlier_ratio"] for c in ("given", "not given"))
    assert g != n


def test_heldout_passes_its_radius_scales_to_the_extractor(monkeypatch, capsys):
    from graphite_bench import heldout

    seen = []
    row = {k: 0.0 for k in ("rot_mse", "rot_rmse", "rot_mae", "trans_rmse", "trans_mae", "success_rate",
                            "adds_success_rate", "seconds_per_pair")}

    def registration(meshes, features, extractor, **kwargs):
        seen.append(extractor.options.radius_scales)
        return {**row, "per_mesh": {}}

    def matching(src, ref, gt, features, extractor=None):
        return {"inlier_ratio": 0.0, "num_matches": 0, "describe_seconds": 0.0}

    monkeypatch.setattr(heldout, "best_fpfh_radius", lambda meshes, **kwargs: (7.5, {7.5: {**row, "per_mesh": {}}}))
    monkeypatch.setattr(heldout, "object_registration", registration)
    monkeypatch.setattr(heldout, "scan_descriptor_matching", matching)
    monkeypatch.setattr(heldout, "load_3dmatch_pair", lambda folder: (None, None, None))
    assert heldout.main(["--data", str(DATA), "--radius-scales", "1", "0.75"]) == 0
    assert heldout.main(["--data", str(DATA)]) == 0
    assert seen == [(1.0, 0.75), (1.0,)]
