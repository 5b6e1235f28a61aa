"""Every script in examples/ runs on real data and does what its docstring says.

The scripts run as real processes (as a user runs them); ``--help`` and the error paths run
in-process through ``runpy`` to save the start-up time. Random weights cannot register, so the
registration checks use ``--features fpfh``; the Graphite paths run with a random-weights file.
"""

from __future__ import annotations

import ast
import json
import re
import runpy
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import data_path

from graphite_features.metrics import relative_pose_errors
from graphite_features.weights import save_weights

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
SCRIPTS = ("fpfh_to_graphite.py", "register_files.py", "describe_folder.py", "visualize_keypoints.py", "reconstruct_folder.py")
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def weights_file(random_net, tmp_path_factory):
    return save_weights(random_net, tmp_path_factory.mktemp("weights") / "random.pt")


@pytest.fixture(scope="module")
def pair():
    folder = data_path("scans", "3dmatch_pair")
    return folder / "src.npy", folder / "ref.npy", folder / "gt.npy"


@pytest.fixture(scope="module")
def fragment():
    return data_path("scans", "3dmatch_fragments", "cloud_bin_0.ply")


def run_script(name: str, *args, timeout: int = 180) -> subprocess.CompletedProcess:
    proc = subprocess.run([sys.executable, str(EXAMPLES / name), *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, cwd=EXAMPLES.parent)
    return proc


def run_in_process(monkeypatch, name: str, *args):
    """Run a script as ``__main__`` in this process; returns its SystemExit code."""
    monkeypatch.setattr(sys, "argv", [name, *map(str, args)])
    with pytest.raises(SystemExit) as exc:
        runpy.run_path(str(EXAMPLES / name), run_name="__main__")
    return exc.value.code


def parse_matrix(text: str) -> np.ndarray:
    """The first 4x4 matrix numpy printed in ``text``."""
    rows = re.findall(r"^\s*\[+\s*([-\d.e+ ]+?)\s*\]+\s*$", text, flags=re.M)
    return np.array([[float(v) for v in row.split()] for row in rows[:4]])


def test_examples_folder_holds_the_documented_scripts():
    assert sorted(p.name for p in EXAMPLES.glob("*.py")) == sorted(SCRIPTS)


@pytest.mark.parametrize("name", SCRIPTS)
def test_every_example_has_a_docstring_and_help(monkeypatch, capsys, name):
    doc = ast.get_docstring(ast.parse((EXAMPLES / name).read_text()))
    assert doc and len(doc.splitlines()) >= 3
    assert run_in_process(monkeypatch, name, "--help") == 0
    out = capsys.readouterr().out
    assert out.startswith("usage:") and "--weights" in out


def test_fpfh_to_graphite_docstring_shows_a_one_line_swap():
    doc = ast.get_docstring(ast.parse((EXAMPLES / "fpfh_to_graphite.py").read_text()))
    removed = [line for line in doc.splitlines() if line.lstrip().startswith("-") and "compute_" in line]
    added = [line for line in doc.splitlines() if line.lstrip().startswith("+") and "compute_" in line]
    assert len(removed) == 1 and "compute_fpfh_feature" in removed[0]
    assert len(added) == 1 and "gf.compute_graphite_feature" in added[0]
    code = (EXAMPLES / "fpfh_to_graphite.py").read_text()
    # the diff's lines are the script's own lines
    assert removed[0].lstrip()[1:].split("=", 1)[1].strip() in code
    assert added[0].lstrip()[1:].split("=", 1)[1].strip().rstrip(")") in code


@pytest.mark.slow
def test_fpfh_to_graphite_registers_the_bundled_pair_with_fpfh():
    proc = run_script("fpfh_to_graphite.py", "--features", "fpfh")
    assert proc.returncode == 0, proc.stderr
    rre, rte = (float(v) for v in re.search(r"rotation error ([\d.]+) deg\s+translation error ([\d.]+) m",
                                            proc.stdout).groups())
    assert rre < 15 and rte < 0.3
    assert "success" in proc.stdout and "33-d features" in proc.stdout
    assert parse_matrix(proc.stdout).shape == (4, 4)


@pytest.mark.slow
def test_fpfh_to_graphite_runs_graphite_with_a_weights_file(weights_file):
    proc = run_script("fpfh_to_graphite.py", "--weights", weights_file, "--voxel-size", 0.2)
    assert proc.returncode == 0, proc.stderr
    assert "graphite:" in proc.stdout and "32-d features" in proc.stdout  # random weights: pose not checked


@pytest.mark.slow
def test_register_files_recovers_the_ground_truth(tmp_path, pair):
    src, ref, gt = pair
    T_file = tmp_path / "T.txt"
    proc = run_script("register_files.py", src, ref, "--features", "fpfh", "--voxel-size", 0.025, "--gt", gt,
                      "-o", T_file)
    assert proc.returncode == 0, proc.stderr
    T = np.loadtxt(T_file)
    np.testing.assert_allclose(parse_matrix(proc.stdout), T, atol=1e-5)
    rre, rte = relative_pose_errors(T, np.load(gt))
    assert rre < 15 and rte < 0.3
    fitness = float(re.search(r"fitness ([\d.]+)", proc.stdout).group(1))
    assert 0 < fitness <= 1


def test_register_files_missing_file_is_one_line(monkeypatch, capsys, tmp_path, pair):
    code = run_in_process(monkeypatch, "register_files.py", pair[0], tmp_path / "missing.ply", "--features", "fpfh")
    assert isinstance(code, str) and code.startswith("register_files.py: error:") and "does not exist" in code
    assert "\n" not in code


@pytest.mark.slow
def test_describe_folder_writes_one_npz_per_cloud(tmp_path, pair, fragment, weights_file):
    folder = tmp_path / "clouds"
    folder.mkdir()
    for source in (pair[0], pair[1], fragment):
        (folder / source.name).symlink_to(source)
    (folder / "notes.txt").write_text("not a cloud")
    (folder / "broken.ply").write_bytes(b"")
    out = tmp_path / "out"
    proc = run_script("describe_folder.py", folder, "-o", out, "--voxel-size", 0.05, "--seeds", 50,
                      "--weights", weights_file, "-q")
    assert proc.returncode == 1  # broken.ply is reported and skipped
    assert proc.stdout == ""
    assert proc.stderr.strip().splitlines() == [
        "describe_folder.py: skipped broken.ply: point cloud file " + repr(str(folder / "broken.ply")) + " is empty (0 bytes)"]
    assert sorted(p.name for p in out.iterdir()) == ["cloud_bin_0.npz", "ref.npz", "src.npz"]
    for name in ("cloud_bin_0", "ref", "src"):
        with np.load(out / f"{name}.npz") as z:
            n = len(z["points"])
            assert z["points"].shape == (n, 3)
            assert z["keypoints"].shape == (50, 3) and z["descriptors"].shape == (50, 32)
            assert z["descriptors"].dtype == np.float32 and z["scores"].shape == (50,)
            assert z["seeds"].shape == (50,) and z["keypoint_indices"].max() < n
            np.testing.assert_allclose(z["keypoints"], z["points"][z["keypoint_indices"]])


def test_describe_folder_rejects_a_missing_folder(monkeypatch, capsys, tmp_path):
    assert run_in_process(monkeypatch, "describe_folder.py", tmp_path / "nope", "-o", tmp_path / "out") == 2
    err = capsys.readouterr().err
    assert "is not a folder" in err.strip().splitlines()[-1]


@pytest.mark.slow
def test_visualize_keypoints_writes_both_pictures(tmp_path, fragment, weights_file):
    kp, desc = tmp_path / "kp.png", tmp_path / "desc.png"
    proc = run_script("visualize_keypoints.py", fragment, "-o", kp, "--voxel-size", 0.05, "--seeds", 100,
                      "--weights", weights_file, "--descriptors", desc, "--descriptor-points", 300)
    assert proc.returncode == 0, proc.stderr
    assert "100 keypoints" in proc.stdout and "300 descriptors" in proc.stdout
    for png in (kp, desc):
        assert png.read_bytes()[:8] == PNG_MAGIC


def test_visualize_keypoints_bad_picture_suffix_fails_first(monkeypatch, capsys, tmp_path, fragment):
    code = run_in_process(monkeypatch, "visualize_keypoints.py", fragment, "-o", tmp_path / "kp.txt")
    assert isinstance(code, str) and "picture path" in code and "\n" not in code


@pytest.mark.slow
def test_reconstruct_folder_joins_overlapping_scans(tmp_path, pair):
    """Three overlapping slabs of a real fragment, each moved: one component, poses.json written."""
    points = np.load(pair[1])
    x = points[:, 0]
    lo, hi = np.percentile(x, [2, 98])
    step = (hi - lo) / 4
    folder = tmp_path / "scans"
    folder.mkdir()
    for k in range(3):
        part = points[(x >= lo + k * step) & (x < lo + (k + 2) * step)]
        np.save(folder / f"scan_{k}.npy", part + [0.1 * k, 0.0, 0.0])
    out = tmp_path / "out"
    proc = run_script("reconstruct_folder.py", folder, "-o", out, "--features", "fpfh", "--voxel-size", 0.05, "--workers", 1, "-q")
    assert proc.returncode == 0, proc.stderr
    doc = json.loads((out / "poses.json").read_text())
    assert [s["component"] for s in doc["scans"]] == [0, 0, 0]
    np.testing.assert_allclose(np.array(doc["scans"][1]["pose"])[:3, 3], [-0.1, 0.0, 0.0], atol=0.05)  # scan 1 was moved by +0.1


def test_reconstruct_folder_needs_two_scans(monkeypatch, capsys, tmp_path):
    assert run_in_process(monkeypatch, "reconstruct_folder.py", tmp_path, "-o", tmp_path / "out") == 2
    assert "at least two scan files" in capsys.readouterr().err
