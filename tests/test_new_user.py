"""A new user's first hour: silent wrong answers, errors outside the hierarchy, feedback.

Every test runs the case a user hit, on real data where the case came from real data.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
import warnings

import numpy as np
import open3d as o3d
import pytest
import torch
import trimesh
from conftest import data_path

import graphite_features as gf
from graphite_features import cli
from graphite_features.assessment import is_unregistered
from graphite_features.device import resolve_device
from graphite_features.errors import InvalidArgumentError, InvalidPointCloudError, WeightsError
from graphite_features.io import PointSet, conversion
from graphite_features.network import GraphiteNet
from graphite_features.registration import estimate_voxel_size
from graphite_features.weights import load_weights, save_weights


@pytest.fixture(scope="module")
def pair():
    folder = data_path("scans", "3dmatch_pair")
    return np.load(folder / "src.npy"), np.load(folder / "ref.npy")


@pytest.fixture(scope="module")
def pair_files():
    folder = data_path("scans", "3dmatch_pair")
    return folder / "src.npy", folder / "ref.npy"


def run(capsys, *argv):
    status = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return status, out, err


# --- 1. units ---------------------------------------------------------------------------------

def test_voxel_in_metres_on_clouds_in_millimetres_is_refused(pair):
    src, ref = pair
    with pytest.raises(InvalidArgumentError, match=r"smaller than the source's point spacing.*mm vs m") as e:
        gf.register(src * 1000, ref * 1000, 0.025, features="fpfh")
    assert "voxel_size=None" in str(e.value) and len(str(e.value).splitlines()) == 1


def test_clouds_in_different_units_name_the_estimate(pair):
    src, ref = pair
    with pytest.raises(InvalidArgumentError, match=r"estimated from the source\) is .*smaller than the target's"):
        gf.register(src, ref * 1000, features="fpfh")
    with pytest.warns(gf.GraphiteWarning, match="estimated voxel size"), \
            pytest.raises(InvalidArgumentError, match="estimated from the source: are both clouds in the same units") as e:
        gf.register(src * 1000, ref, features="fpfh")
    assert "use a smaller voxel_size" not in str(e.value)


def test_voxel_far_above_the_estimate_warns(pair):
    src, ref = pair
    with pytest.warns(gf.GraphiteWarning, match=r"voxel_size=0.5 is .*x the source's estimated voxel size"), \
            pytest.warns(gf.GraphiteWarning, match=r"voxel_size=0.5 is .*x the target's estimated voxel size"):
        gf.register(src, ref, 0.5, features="fpfh", icp=False)


def test_cli_refuses_the_millimetre_case_in_one_line(capsys, tmp_path, pair):
    src, ref = pair
    np.save(tmp_path / "src_mm.npy", src * 1000)
    np.save(tmp_path / "ref_mm.npy", ref * 1000)
    status, out, err = run(capsys, "register", tmp_path / "src_mm.npy", tmp_path / "ref_mm.npy", "--features", "fpfh",
                           "--voxel-size", 0.025)
    assert status == 1 and out == ""
    assert len(err.strip().splitlines()) == 1 and "mm vs m" in err


@pytest.mark.slow
def test_cli_prints_the_voxel_size_used(capsys, pair_files, pair):
    status, out, _ = run(capsys, "register", *pair_files, "--features", "fpfh", "--json")
    assert status == 0
    report = json.loads(out)
    assert report["voxel_size"] == pytest.approx(estimate_voxel_size(pair[0]))
    assert report["voxel_size_estimated"] is True and report["success"] is True
    status, out, _ = run(capsys, "register", *pair_files, "--features", "fpfh", "--voxel-size", 0.03, "--no-icp")
    assert status == 0 and "voxel_size 0.03 (given)" in out.splitlines()[-1]


def test_near_identity_with_no_fitness_is_a_failure(pair):
    src, ref = pair
    far = ref + np.array([5.0, 0.0, 0.0])  # no overlap at the identity, and RANSAC (alone) can accept nothing
    config = gf.RegistrationConfig(ransac_distance_factor=1e-6, consistency_filter=False, estimator="ransac")
    with pytest.warns(gf.GraphiteWarning, match="registration failed: fitness 0.0000 with a near-identity motion"):
        result = gf.register(src, far, 0.025, features="fpfh", config=config)
    assert is_unregistered(result, result.fitness, 0.025)
    verdict = gf.assess_registration(src, far, result, 0.025)
    assert not verdict.success and "near-identity" in verdict.reason


def test_is_unregistered_needs_both_signs():
    moved = np.eye(4)
    moved[:3, 3] = (0.5, 0, 0)
    assert is_unregistered(np.eye(4), 0.006, 0.025)
    assert not is_unregistered(np.eye(4), 0.6, 0.025)  # already aligned scans: identity is right
    assert not is_unregistered(moved, 0.006, 0.025)  # a real (if poor) motion


def test_cli_exits_3_on_a_near_identity_result(capsys, monkeypatch, pair_files):
    import graphite_features.registration as registration

    def fake_register(*args, **kwargs):
        return o3d.pipelines.registration.RegistrationResult()  # what a failed register returns

    monkeypatch.setattr(registration, "register", fake_register)
    status, out, err = run(capsys, "register", *pair_files, "--features", "fpfh", "--json")
    assert status == cli.EXIT_NOT_SUCCESSFUL
    assert json.loads(out)["success"] is False
    assert "registration failed" in err and "units" in err


def test_too_small_radius_warning_names_the_spacing_not_densify(pair):
    src, _ = pair
    ext = gf.GraphiteExtractor(weights=GraphiteNet(), patch_radius=0.01, num_seeds=10)
    with pytest.warns(gf.GraphiteWarning, match=r"fewer than 4 points.*about 0.02\d* apart.*units") as rec:
        ext.compute(src)
    assert not any("densify" in str(w.message) for w in rec)


# --- 2. full-resolution clouds ------------------------------------------------------------------

def test_full_resolution_scan_warns_and_says_how_to_downsample(random_net):
    path = data_path("scans", "3dmatch_fragments", "cloud_bin_0.ply")
    # a radius in metres (the default follows the cloud's spacing, which fits any density)
    ext = gf.GraphiteExtractor(weights=random_net, num_seeds=20, patch_radius=0.25)
    with pytest.warns(gf.GraphiteWarning, match=r"too dense.*voxel_down_sample\(0.025\)"):
        ext.compute(path)
    down = o3d.io.read_point_cloud(str(path)).voxel_down_sample(0.025)
    with warnings.catch_warnings():
        warnings.simplefilter("error", gf.GraphiteWarning)
        ext.compute(down)


# --- 3. meshes by path --------------------------------------------------------------------------

def test_mesh_file_is_sampled_like_the_trimesh_object():
    path = data_path("meshes", "duck.ply")
    by_path = conversion.as_point_set(path)
    by_object = conversion.as_point_set(trimesh.load(path))
    assert len(by_path) == conversion.MESH_SAMPLE_COUNT
    np.testing.assert_array_equal(by_path.points, by_object.points)
    np.testing.assert_array_equal(by_path.normals, by_object.normals)


def test_small_mesh_by_path_is_described(object_extractor):
    knn = object_extractor.replace(patch_radius=None)  # the cube is about 100 units wide
    out = knn.compute(data_path("meshes", "7_8ths_cube.ply"), seeds=10)  # 14 vertices, 20 000 samples
    assert out.descriptors.shape == (10, 32)


def test_point_cloud_ply_is_still_read_as_points():
    path = data_path("scans", "dragon_range", "dragonStandRight_0.ply")
    assert len(gf.read_point_cloud(path)) == len(o3d.io.read_point_cloud(str(path)).points)


# --- 4. (N, 6) arrays ---------------------------------------------------------------------------

def test_xyz_rgb_array_is_not_taken_as_normals(tmp_path, duck_cloud):
    rgb = np.random.default_rng(0).integers(0, 256, (len(duck_cloud), 3)).astype(np.float64)
    xyzrgb = np.hstack([duck_cloud[:, :3], rgb])
    with pytest.raises(InvalidPointCloudError, match=r"not unit normals.*arr\[:, :3\].*PointSet"):
        estimate_voxel_size(xyzrgb)
    np.save(tmp_path / "xyzrgb.npy", xyzrgb)
    with pytest.raises(InvalidPointCloudError, match="not unit normals"):
        gf.read_point_cloud(tmp_path / "xyzrgb.npy")


def test_unit_normals_and_explicit_point_set_are_accepted(duck_cloud, object_extractor):
    float32 = duck_cloud.astype(np.float32)  # unit within float32 rounding
    a = object_extractor.compute(float32, seeds=8)
    scaled = PointSet(duck_cloud[:, :3], duck_cloud[:, 3:] * 3.0)  # explicit normals of any length
    b = object_extractor.compute(scaled, seeds=8)
    c = object_extractor.compute(duck_cloud, seeds=8)
    np.testing.assert_allclose(b.descriptors, c.descriptors, atol=1e-6)
    assert a.descriptors.shape == (8, 32)


def test_point_set_is_exported_and_returned():
    assert PointSet is conversion.PointSet
    assert isinstance(gf.read_point_cloud(data_path("scans", "3dmatch_pair", "src.npy")), PointSet)


# --- errors that escaped the hierarchy ----------------------------------------------------------

@pytest.mark.parametrize("device", ["mps", "xpu", "meta"])
def test_unsupported_devices_are_refused_in_one_place(device):
    with pytest.raises(InvalidArgumentError, match=rf"device '{device}' is not supported"):
        resolve_device(device)
    with pytest.raises(InvalidArgumentError, match="not supported"):
        gf.GraphiteExtractor(weights=GraphiteNet(), device=device)


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the message without CUDA")
def test_cuda_without_cuda_is_refused():
    with pytest.raises(InvalidArgumentError, match="CUDA is not available"):
        resolve_device("cuda:1")


def test_cli_device_option(capsys, tmp_path, pair_files):
    status, _, err = run(capsys, "describe", pair_files[0], "-o", tmp_path / "x.npz", "--device", "mps")
    assert status == 1 and "not supported" in err and len(err.strip().splitlines()) == 1
    status, _, err = run(capsys, "register", *pair_files, "--device", "mps")
    assert status == 1 and "not supported" in err


@pytest.mark.parametrize("bad", [np.eye(3), np.zeros((4, 4, 1)), np.full((4, 4), np.nan), "identity"])
def test_assess_registration_rejects_bad_transformations(bad, duck_cloud):
    with pytest.raises(InvalidArgumentError, match="transformation"):
        gf.assess_registration(duck_cloud, duck_cloud, bad, 0.025)


def test_estimate_voxel_size_takes_any_cloud(pair):
    src, _ = pair
    path = data_path("scans", "3dmatch_pair", "src.npy")
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src.astype(np.float64)))
    expected = estimate_voxel_size(src)
    assert estimate_voxel_size(pcd) == pytest.approx(expected)
    assert estimate_voxel_size(path) == pytest.approx(expected)
    with pytest.raises(InvalidPointCloudError):
        estimate_voxel_size("nope.ply")


def test_corrupt_weights_message_is_short_and_safe(tmp_path, random_net):
    path = save_weights(random_net, tmp_path / "w.pt")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 3])
    with pytest.raises(WeightsError) as e:
        load_weights(path)
    message = str(e.value)
    assert len(message) < 200 and "\n" not in message
    assert "weights_only" not in message and e.value.__suppress_context__
    torch.save({"a": torch.nn.Linear(2, 2)}, tmp_path / "pickled.pt")  # needs unsafe loading
    with pytest.raises(WeightsError) as e:
        load_weights(tmp_path / "pickled.pt")
    assert "weights_only" not in str(e.value) and len(str(e.value)) < 200


def test_describe_reports_the_file_it_writes(capsys, tmp_path, pair_files):
    status, out, _ = run(capsys, "describe", pair_files[0], "-o", tmp_path / "b.txt", "--seeds", 10,
                         "--weights", save_weights(GraphiteNet(), tmp_path / "w.pt"))
    assert status == 0
    assert out.strip().endswith(str(tmp_path / "b.txt.npz")) and (tmp_path / "b.txt.npz").is_file()


@pytest.mark.slow
def test_register_quiet_still_prints_the_result(capsys, tmp_path, pair_files):
    status, out, err = run(capsys, "register", *pair_files, "--features", "fpfh", "--no-icp", "-q")
    assert status == 0 and err == ""
    assert np.array([[float(v) for v in line.strip(" []").split()] for line in out.strip().splitlines()]).shape == (4, 4)
    status, out, _ = run(capsys, "register", *pair_files, "--features", "fpfh", "--no-icp", "-q", "-o", tmp_path / "T.txt")
    assert status == 0 and out == "" and np.loadtxt(tmp_path / "T.txt").shape == (4, 4)


def test_min_score_failure_names_both_counts(pair, random_net):
    src, ref = pair
    ext = gf.GraphiteExtractor(weights=random_net, num_seeds=50)
    with pytest.warns(gf.GraphiteWarning, match=r"\d+ source and \d+ target patches have a score above min_score=0.9999"):
        result = gf.register(src, ref, 0.025, features=ext, min_score=0.9999)
    assert result.fitness == 0


@pytest.mark.slow
def test_no_dependency_warning_leaks_under_error_filter():
    """A fresh process: torch warns about sparse CSR tensors once per process, on first use."""
    code = textwrap.dedent("""
        import warnings, numpy as np, torch
        import graphite_features as gf
        from graphite_features.network import GraphiteNet
        torch.manual_seed(0)
        warnings.simplefilter("error")
        ext = gf.GraphiteExtractor(weights=GraphiteNet().eval(), patch_radius=0.3, num_seeds=20)
        with warnings.catch_warnings(record=True) as seen:
            warnings.simplefilter("always")
            ext.compute(np.random.default_rng(0).random((400, 3)))
        ext.compute(np.random.default_rng(1).random((400, 3)))
        print("leaked:", [str(w.message)[:60] for w in seen])
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip() == "leaked: []", proc.stdout


# --- control and feedback -----------------------------------------------------------------------

def test_register_reports_progress_within_stages(pair):
    src, ref = pair
    calls = []
    gf.register(src, ref, 0.025, features="fpfh", config=gf.RegistrationConfig(max_iteration=2000, num_seeds=500),
                progress=lambda *a: calls.append(a))
    stages = list(dict.fromkeys(stage for stage, _, _ in calls))
    assert stages == ["describing source", "describing target", "RANSAC", "consensus", "ICP"]  # 500 FPFH points: weak support
    for stage in stages:
        done = [(d, t) for s, d, t in calls if s == stage]
        assert done[0][0] == 0 and done[-1][0] == done[-1][1]  # starts at 0, ends full


def test_register_progress_counts_graphite_patches(pair, random_net):
    src, ref = pair
    calls = []
    ext = gf.GraphiteExtractor(weights=random_net, num_seeds=300, batch_size=100)
    gf.register(src, ref, 0.025, features=ext, icp=False, config=gf.RegistrationConfig(max_iteration=2000),
                progress=lambda *a: calls.append(a))
    source = [d for s, d, _ in calls if s == "describing source"]
    assert source == sorted(source) and len(source) >= 3 and source[-1] == 300


def test_bench_reports_the_machine_load(tmp_path):
    from graphite_bench.suite import describe_load, machine_load, run_suite

    run_suite(tmp_path, data=data_path(), parts=(), log=lambda msg: None)
    assert "load average" in (tmp_path / "benchmarks.md").read_text()
    load = json.loads((tmp_path / "results.json").read_text())["load"]
    assert load["start"]["torch_threads"] == torch.get_num_threads() and load["start"]["cores"] >= 1
    busy = {"cores": 2, "torch_threads": 2, "load_average": 5.0}
    assert "busy" in describe_load(busy, busy)
    assert "busy" not in describe_load({**busy, "load_average": 0.5})
    assert set(machine_load()) == {"cores", "torch_threads", "load_average"}


def test_docs_swap_fpfh_for_the_models_own_radius():
    """The quickstart's FPFH -> Graphite swap and the example describe with the model's own radius (search_param None),
    not a radius typed from the model card, so they stay right whichever model is the default."""
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    assert gf.RegistrationConfig().patch_radius_factor is None  # register takes it from the model
    for page in (root / "docs" / "quickstart.md", root / "examples" / "fpfh_to_graphite.py", root / "README.md"):
        text = page.read_text()
        assert re.search(r"compute_graphite_feature\(\w+, None", text), page.name
        assert not re.search(r"compute_graphite_feature\(.*radius=voxel_size \* \d+", text), page.name


@pytest.mark.slow
def test_two_threads_describe_both_clouds_at_once_with_the_one_thread_result(pair, random_net):
    """With two threads register describes source and target side by side, one thread each, so its
    result is bit for bit the one-thread result; the progress calls come from the two workers."""
    import threading

    src, ref = pair
    ext = gf.GraphiteExtractor(weights=random_net, num_seeds=300)
    cfg = gf.RegistrationConfig(max_iteration=2000)
    seen = set()
    two = gf.register(src, ref, 0.025, features=ext, config=cfg, num_threads=2,
                      progress=lambda stage, *_: seen.add((stage, threading.current_thread().name)))
    one = gf.register(src, ref, 0.025, features=ext, config=cfg, num_threads=1)
    np.testing.assert_array_equal(np.asarray(two.transformation), np.asarray(one.transformation))
    describing = {name for stage, name in seen if stage.startswith("describing")}
    assert len(describing) == 2 and all(name.startswith("graphite-describe") for name in describing)
    assert {name for stage, name in seen if stage == "RANSAC"} == {threading.current_thread().name}


@pytest.mark.slow
def test_arrays_and_open3d_clouds_do_not_import_trimesh():
    """Only a trimesh object or a mesh file needs trimesh; importing it costs a process's first call about 0.5 s."""
    code = (
        "import sys, numpy as np, open3d as o3d\n"
        "from graphite_features.io.conversion import as_point_set\n"
        "as_point_set(np.random.default_rng(0).random((50, 3)))\n"
        "as_point_set(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.random.default_rng(1).random((50, 3)))))\n"
        "print('trimesh' in sys.modules)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "False"
