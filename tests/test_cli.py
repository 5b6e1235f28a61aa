"""The ``graphite`` command line on real data: outputs, exit codes, one-line errors.

Most commands run in-process through ``cli.main`` (fast); a few run as real processes to check
the console entry point end to end. Random weights cannot register, so registration correctness
is checked with ``--features fpfh``; Graphite paths run with a seeded random-weights file.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from conftest import data_path

import graphite_features as gf
from graphite_features import cli
from graphite_features.demo import load_sample_pair
from graphite_features.errors import InvalidArgumentError
from graphite_features.metrics import SUCCESS_RRE_DEG, SUCCESS_RTE, relative_pose_errors
from graphite_features.registration import default_extractor
from graphite_features.weights import save_weights

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def pair():
    folder = data_path("scans", "3dmatch_pair")
    return folder / "src.npy", folder / "ref.npy", np.load(folder / "gt.npy")


@pytest.fixture(scope="module")
def fragment():
    return data_path("scans", "3dmatch_fragments", "cloud_bin_0.ply")


@pytest.fixture(scope="module")
def weights_file(random_net, tmp_path_factory):
    return save_weights(random_net, tmp_path_factory.mktemp("weights") / "random.pt")


def run(capsys, *argv):
    """(exit status, stdout, stderr) of ``graphite ARGV`` run in-process."""
    status = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return status, out, err


def assert_png(path, max_kb=None):
    assert path.is_file(), path
    assert path.read_bytes()[:8] == PNG_MAGIC
    if max_kb:
        assert path.stat().st_size < max_kb * 1024


def assert_one_line_error(err: str, fragment: str):
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "error:" in lines[0] and fragment in lines[0], err
    assert "Traceback" not in err


# --- version, help, config -------------------------------------------------------------------

@pytest.mark.slow
def test_version_as_a_process():
    proc = subprocess.run([sys.executable, "-m", "graphite_features.cli", "--version"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0
    assert proc.stdout.strip() == f"graphite_features {gf.__version__}"


def test_version_in_process(capsys):
    status, out, _ = run(capsys, "--version")
    assert status == 0 and gf.__version__ in out


@pytest.mark.parametrize("command", ["describe", "register", "demo", "train", "dump-config"])
def test_every_command_has_help(capsys, command):
    status, out, _ = run(capsys, command, "--help")
    assert status == 0
    assert out.startswith(f"usage: graphite {command}")


def test_train_subcommand_keeps_its_options(capsys):
    status, out, _ = run(capsys, "train", "--help")
    assert status == 0
    for option in ("--output", "--stage", "--mesh-dir", "--quick", "--resume", "--device", "--stage1-steps"):
        assert option in out


def test_dump_config_prints_the_defaults(capsys):
    status, out, _ = run(capsys, "dump-config")
    assert status == 0
    cfg = json.loads(out)
    assert cfg["extractor"]["patch_radius"] is None and cfg["extractor"]["patch_size"] is None  # the model's own
    assert cfg["registration"]["graphite_num_seeds"] == gf.RegistrationConfig().graphite_num_seeds


# --- describe --------------------------------------------------------------------------------

def test_describe_writes_npz_and_pictures(capsys, tmp_path, pair, weights_file):
    src, _, _ = pair
    out, kp_png, desc_png = tmp_path / "sub" / "src.npz", tmp_path / "kp.png", tmp_path / "desc.png"
    status, stdout, err = run(capsys, "describe", src, "-o", out, "--seeds", 64, "--weights", weights_file,
                              "--plot", kp_png, "--plot-descriptors", desc_png)
    assert status == 0, err
    assert "described 64 patches" in stdout
    points = np.load(src)
    with np.load(out) as z:
        assert set(z.files) == {"keypoints", "descriptors", "scores", "seeds", "keypoint_indices"}
        assert z["keypoints"].shape == (64, 3) and z["keypoints"].dtype == np.float64
        assert z["descriptors"].shape == (64, 32) and z["descriptors"].dtype == np.float32
        assert z["scores"].shape == (64,) and z["seeds"].shape == (64,) and z["keypoint_indices"].shape == (64,)
        np.testing.assert_allclose(np.linalg.norm(z["descriptors"], axis=1), 1.0, atol=1e-5)
        assert ((z["scores"] >= 0) & (z["scores"] <= 1)).all()
        np.testing.assert_allclose(z["keypoints"], points[z["keypoint_indices"]], atol=1e-6)
    assert_png(kp_png)
    assert_png(desc_png)


def test_describe_downsampled_ply_keeps_the_described_points(capsys, tmp_path, fragment, weights_file):
    out = tmp_path / "frag.npz"
    status, _, err = run(capsys, "describe", fragment, "-o", out, "--voxel-size", 0.05, "--seeds", 40,
                         "--weights", weights_file, "-q")
    assert status == 0, err
    with np.load(out) as z:
        n = len(z["points"])
        assert 1000 < n < 258342  # downsampled from the 258k-point fragment
        assert z["descriptors"].shape == (40, 32)
        assert z["seeds"].max() < n and z["keypoint_indices"].max() < n
        np.testing.assert_allclose(z["keypoints"], z["points"][z["keypoint_indices"]])


def test_describe_seeds_file_and_quiet(capsys, tmp_path, fragment, weights_file):
    keypoints = np.loadtxt(data_path("scans", "3dmatch_fragments", "cloud_bin_0_keypoints.txt"), dtype=np.int64)
    seeds_file = tmp_path / "seeds.txt"
    np.savetxt(seeds_file, keypoints[:12], fmt="%d")
    out = tmp_path / "frag.npz"
    status, stdout, err = run(capsys, "describe", fragment, "-o", out, "--seeds-file", seeds_file,
                              "--weights", weights_file, "-q")
    assert status == 0, err
    # -q: no summary, no progress bar; the radius follows the full-resolution fragment's spacing, so no density warning
    assert stdout == "" and err == ""
    with np.load(out) as z:
        np.testing.assert_array_equal(z["seeds"], keypoints[:12])
        assert z["descriptors"].shape == (12, 32)


def test_describe_with_progress_equals_one_compute_and_reports_every_batch(random_net):
    pts = np.load(data_path("scans", "3dmatch_pair", "src.npy"))[::20]
    ext = gf.GraphiteExtractor(weights=random_net, num_seeds=45, batch_size=16)  # three batches, the last short
    shown = cli.describe_with_progress(ext, pts, quiet=True)
    whole = ext.compute(pts)
    for name in ("seeds", "keypoint_indices"):
        np.testing.assert_array_equal(getattr(shown, name), getattr(whole, name))
    np.testing.assert_array_equal(shown.descriptors, whole.descriptors)
    calls = []
    ext.compute(pts, progress=lambda done, total: calls.append((done, total)))
    assert calls == [(16, 45), (32, 45), (45, 45)]


# --- register and demo ------------------------------------------------------------------------

@pytest.mark.slow
def test_register_fpfh_recovers_the_ground_truth(capsys, tmp_path, pair):
    src, ref, gt = pair
    T_file, png = tmp_path / "T.txt", tmp_path / "reg.png"
    status, stdout, err = run(capsys, "register", src, ref, "--features", "fpfh", "--voxel-size", 0.025,
                              "-o", T_file, "--plot", png, "--json")
    assert status == 0, err
    report = json.loads(stdout)
    T = np.array(report["transformation"])
    np.testing.assert_allclose(np.loadtxt(T_file), T, atol=1e-12)
    rre, rte = relative_pose_errors(T, gt)
    assert rre < SUCCESS_RRE_DEG and rte < SUCCESS_RTE
    assert 0 < report["fitness"] <= 1
    assert_png(png)


def test_register_text_output(capsys, pair):
    src, ref, _ = pair
    status, stdout, _ = run(capsys, "register", src, ref, "--features", "fpfh", "--no-icp")
    assert status == 0
    lines = stdout.strip().splitlines()
    assert len(lines) == 5 and lines[-1].startswith("fitness")
    T = np.array([[float(v) for v in line.strip(" []").split()] for line in lines[:4]])
    np.testing.assert_allclose(T[3], [0, 0, 0, 1])


def test_register_graphite_with_a_weights_file(capsys, pair, weights_file):
    src, ref, _ = pair
    status, stdout, err = run(capsys, "register", src, ref, "--weights", weights_file, "--voxel-size", 0.1,
                              "--num-seeds", 150, "--json")
    assert status in (0, cli.EXIT_NOT_SUCCESSFUL), err  # random weights: any pose, but it must run
    assert np.array(json.loads(stdout)["transformation"]).shape == (4, 4)
    assert "Traceback" not in err


@pytest.mark.slow
def test_demo_fpfh_meets_the_3dmatch_rule(capsys, tmp_path):
    out = tmp_path / "demo"
    status, stdout, err = run(capsys, "demo", "--features", "fpfh", "--out", out)
    assert status == 0, err
    assert "success" in stdout
    T = np.loadtxt(out / "transformation_fpfh.txt")
    rre, rte = relative_pose_errors(T, load_sample_pair()[2])
    assert rre < 15.0 and rte < 0.3
    assert_png(out / "before_after.png", max_kb=600)


# --- bad input: one line on stderr, non-zero exit ---------------------------------------------

@pytest.fixture()
def bad_inputs(tmp_path, pair, weights_file):
    src, ref, _ = pair
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"not a torch file")
    garbage_seeds = tmp_path / "seeds.txt"
    garbage_seeds.write_text("1\ntwo\n")
    out = tmp_path / "out.npz"
    w = ("--weights", weights_file)
    return {
        "missing cloud": ((("describe", tmp_path / "missing.ply", "-o", out) + w), 1, "does not exist"),
        "unsupported suffix": ((("describe", garbage_seeds, "-o", out) + w), 1, "unsupported suffix"),
        "missing -o": (("describe", src), 2, "required"),
        "bad float": (("describe", src, "-o", out, "--radius", "abc"), 2, "invalid float value"),
        "negative radius": ((("describe", src, "-o", out, "--radius", "-1") + w), 1, "patch_radius"),
        "missing weights": (("describe", src, "-o", out, "--weights", tmp_path / "none.pt"), 1, "weights file"),
        "corrupt weights": (("describe", src, "-o", out, "--weights", corrupt), 1, "corrupt"),
        "bad picture suffix": ((("describe", src, "-o", out, "--plot", "kp.xyz") + w), 1, "picture path"),
        "missing seeds file": ((("describe", src, "-o", out, "--seeds-file", tmp_path / "s.txt") + w), 1, "seeds file"),
        "garbage seeds file": ((("describe", src, "-o", out, "--seeds-file", garbage_seeds) + w), 1, "integer"),
        "seeds and seeds file": ((("describe", src, "-o", out, "--seeds", "3", "--seeds-file", garbage_seeds) + w),
                                 2, "not allowed with"),
        "output is a folder": ((("describe", src, "-o", tmp_path) + w), 1, "is a folder"),
        "missing target": (("register", src, tmp_path / "none.npy", "--features", "fpfh"), 1, "does not exist"),
        "unknown features": (("register", src, ref, "--features", "sift"), 2, "invalid choice"),
        "zero voxel": (("register", src, ref, "--features", "fpfh", "--voxel-size", "0"), 1, "voxel_size"),
        "demo features": (("demo", "--features", "nope"), 2, "invalid choice"),
        "unknown option": (("dump-config", "--frob"), 2, "unrecognized arguments"),
        "unknown command": (("frob",), 2, "invalid choice"),
        "no command": ((), 2, "give a command"),
    }


@pytest.mark.parametrize("case", [
    "missing cloud", "unsupported suffix", "missing -o", "bad float", "negative radius", "missing weights",
    "corrupt weights", "bad picture suffix", "missing seeds file", "garbage seeds file", "seeds and seeds file",
    "output is a folder", "missing target", "unknown features", "zero voxel", "demo features", "unknown option",
    "unknown command", "no command",
])
def test_bad_input_gives_one_line_and_nonzero_exit(capsys, bad_inputs, case):
    argv, expected_status, fragment = bad_inputs[case]
    status, stdout, err = run(capsys, *argv)
    assert status == expected_status
    assert stdout == ""
    assert_one_line_error(err, fragment)


@pytest.mark.slow
def test_missing_file_error_as_a_process(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "graphite_features.cli", "describe", str(tmp_path / "nope.ply"),
                           "-o", str(tmp_path / "x.npz")], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1
    assert_one_line_error(proc.stderr, "does not exist")
    assert proc.stderr.startswith("graphite describe: error:")


def test_missing_bundled_weights_error_says_what_to_do(capsys, monkeypatch, tmp_path, pair):
    import graphite_features.weights as weights

    monkeypatch.setattr(weights, "bundled_weights_path", lambda: tmp_path / "graphite.pt")
    status, _, err = run(capsys, "demo", "--out", tmp_path / "demo")
    assert status == 1
    assert_one_line_error(err, "pass --weights NAME_OR_PATH or --features fpfh")
    status, _, err = run(capsys, "describe", pair[0], "-o", tmp_path / "x.npz")
    assert status == 1
    assert_one_line_error(err, "does not exist; pass --weights NAME_OR_PATH")


def test_register_passes_the_device_and_builds_no_extractor(capsys, monkeypatch, pair, weights_file):
    import open3d as o3d

    from graphite_features import extractor, registration

    calls = []
    monkeypatch.setattr(registration, "register", lambda *a, **kw: calls.append(kw) or
                        o3d.pipelines.registration.RegistrationResult())
    monkeypatch.setattr(extractor.GraphiteExtractor, "__init__", lambda *a, **kw: pytest.fail("the CLI built an extractor"))
    src, ref, _ = pair
    status, _, _ = run(capsys, "register", src, ref, "--weights", weights_file, "--device", "cpu", "-q")
    assert status == cli.EXIT_NOT_SUCCESSFUL  # the stand-in result has fitness 0
    assert calls[0]["features"] == str(weights_file) and "device" not in calls[0]  # register builds its own extractor


def test_register_unsupported_device_is_one_clear_line(capsys, pair):
    src, ref, _ = pair
    status, stdout, err = run(capsys, "register", src, ref, "--device", "mps")
    assert status == 1 and err.count("\n") == 1 and "'mps' is not supported" in err and "Traceback" not in err
    with pytest.raises(InvalidArgumentError, match="not supported"):
        default_extractor(0.025, device="mps")


def test_describe_viewpoint_reaches_the_frames(capsys, tmp_path, pair, weights_file):
    src, _, _ = pair
    outs = []
    for extra in ([], ["--viewpoint", 0, 0, 5]):
        outs.append(tmp_path / f"d{len(extra)}.npz")
        status, _, err = run(capsys, "describe", src, "-o", outs[-1], "--seeds", 32, "--weights", weights_file, "-q", *extra)
        assert status == 0, err
    with np.load(outs[0]) as a, np.load(outs[1]) as b:
        np.testing.assert_array_equal(a["seeds"], b["seeds"])
        assert np.abs(a["descriptors"] - b["descriptors"]).max() > 1e-4  # some frames turned to face the sensor
    status, _, err = run(capsys, "describe", src, "-o", tmp_path / "x.npz", "--viewpoint", 0, "nan", 0, "-q")
    assert status != 0 and "viewpoint" in err


def test_register_radius_scales_reach_the_registration_config(capsys, monkeypatch, pair):
    import open3d as o3d

    from graphite_features import registration

    calls = []
    monkeypatch.setattr(registration, "register", lambda *a, **kw: calls.append(kw) or
                        o3d.pipelines.registration.RegistrationResult())
    src, ref, _ = pair
    run(capsys, "register", src, ref, "--radius-scales", "1", "0.75", "-q")
    assert calls[0]["config"].graphite_radius_scales == (1.0, 0.75)
    run(capsys, "register", src, ref, "-q")
    assert calls[1]["config"] is None  # no flag: register's own defaults
    status, _, err = run(capsys, "register", src, ref, "--radius-scales", "1", "0")
    assert status == 1 and "graphite_radius_scales" in err and "Traceback" not in err


def test_register_consistency_filter_flag_turns_the_filter_on_and_off(capsys, monkeypatch, pair):
    import open3d as o3d

    from graphite_features import registration

    calls = []
    monkeypatch.setattr(registration, "register", lambda *a, **kw: calls.append(kw) or
                        o3d.pipelines.registration.RegistrationResult())
    src, ref, _ = pair
    run(capsys, "register", src, ref, "--consistency-filter", "-q")
    run(capsys, "register", src, ref, "--no-consistency-filter", "--mutual-filter", "-q")
    run(capsys, "register", src, ref, "--no-mutual-filter", "-q")
    assert [c["config"].consistency_filter for c in calls[:2]] == [True, False] and calls[2]["config"] is None
    assert [c.get("mutual_filter") for c in calls] == [None, True, False]  # not given: register's default
    run(capsys, "register", src, ref, "--estimator", "ransac", "-q")
    assert calls[3]["config"].estimator == "ransac"
    status, _, err = run(capsys, "register", src, ref, "--estimator", "magic")
    assert status != 0 and "invalid choice" in err
