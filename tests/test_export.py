"""ONNX export: the exported file runs in onnxruntime and gives the plain path's descriptors."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from conftest import data_path

import graphite_features as gf
from graphite_features.cli import main
from graphite_features.errors import InvalidArgumentError
from graphite_features.export import DensePatchNetwork, dense_normalized_adjacency, export_model
from graphite_features.graph import build_patch_graph

ort = pytest.importorskip("onnxruntime")
onnx = pytest.importorskip("onnx")


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    path = tmp_path_factory.mktemp("export") / "graphite-scans.onnx"
    export_model(path, "graphite-scans", keypoints=True)
    return path


@pytest.fixture(scope="module")
def scan_patches():
    src = np.load(data_path("scans", "3dmatch_pair", "src.npy"))
    ext = gf.GraphiteExtractor(voxel_size=0.025, viewpoint=(0, 0, 0), num_seeds=300, num_threads=1)
    features, mask = ext.patch_inputs(src)
    return ext, src, features, mask


def _session(path):
    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])


def test_dense_adjacency_equals_the_sparse_patch_graph():
    rng = np.random.default_rng(0)
    xyz = torch.from_numpy(rng.uniform(-1, 1, (6, 40, 3)).astype(np.float32))
    mask = torch.ones(6, 40, dtype=torch.bool)
    mask[2, 25:] = False
    mask[4, 1:] = False  # a lone seed: no edges at all
    dense = dense_normalized_adjacency(xyz, mask, 2.0)
    graph = build_patch_graph(xyz, mask, 2.0)
    sparse = graph.adjacency.to_dense()
    slots = graph.node_slot.numpy()
    flat = dense.reshape(6 * 40, 40)
    expected = torch.zeros(6 * 40, 6 * 40)
    for b in range(6):
        expected[b * 40:(b + 1) * 40, b * 40:(b + 1) * 40] = flat[b * 40:(b + 1) * 40]
    np.testing.assert_allclose(expected[slots][:, slots].numpy(), sparse.numpy(), atol=1e-6)
    assert torch.count_nonzero(dense[4]) == 0


def test_onnx_runs_and_equals_the_dense_torch_network(exported, scan_patches):
    ext, _, features, mask = scan_patches
    desc, values, scores = _session(exported).run(None, {"features": features, "mask": mask})
    with torch.inference_mode():
        ref = DensePatchNetwork(ext.model, keypoints=True)(torch.from_numpy(features), torch.from_numpy(mask))
    np.testing.assert_allclose(desc, ref[0].numpy(), atol=1e-5)
    np.testing.assert_allclose(values, ref[1].numpy(), atol=1e-5)
    np.testing.assert_allclose(scores, ref[2].numpy(), atol=1e-5)
    assert desc.shape == (300, 32) and values.shape == mask.shape and scores.shape == (300,)
    np.testing.assert_allclose(np.linalg.norm(desc, axis=1), 1.0, atol=1e-5)
    assert (values[~mask] == 0).all()


def test_onnx_descriptors_match_the_extractor(exported, scan_patches):
    """Equal to 1e-5 but where an edge lies at the graph's threshold distance within a float32
    rounding (torch's vectorised square root is not always correctly rounded): such patches, a few
    per cent on a voxel grid, still point the same way."""
    ext, src, features, mask = scan_patches
    desc = _session(exported).run(["descriptors"], {"features": features, "mask": mask})[0]
    plain = ext.compute_descriptors(src)
    close = np.abs(desc - plain).max(axis=1) <= 1e-5
    assert close.mean() >= 0.85, close.mean()
    assert np.einsum("ij,ij->i", desc, plain).min() > 0.99


def test_onnx_takes_any_batch_and_width(exported, scan_patches):
    _, _, features, mask = scan_patches
    width = int(mask[:7].sum(axis=1).max())
    narrow = _session(exported).run(["descriptors"], {"features": features[:7, :width].copy(), "mask": mask[:7, :width].copy()})[0]
    full = _session(exported).run(["descriptors"], {"features": features[:7], "mask": mask[:7]})[0]
    np.testing.assert_allclose(narrow, full, atol=1e-6)


def test_export_writes_the_settings_into_the_file(exported):
    props = {p.key: p.value for p in onnx.load(str(exported)).metadata_props}
    settings = json.loads(props["graphite.settings"])
    assert settings["patch_radius_voxels"] == 16.0 and settings["patch_size"] == 128
    assert settings["frame"] == "toldi" and settings["sampling"] == "spread"
    assert json.loads(props["graphite.model"])["name"] == "graphite-scans"


def test_export_refuses_bad_requests(tmp_path):
    with pytest.raises(InvalidArgumentError, match="format"):
        export_model(tmp_path / "m.onnx", fmt="tflite")
    with pytest.raises(InvalidArgumentError, match="does not exist"):
        export_model(tmp_path / "missing" / "m.onnx")


def test_cli_export(tmp_path, capsys):
    out = tmp_path / "objects.onnx"
    assert main(["export", "--weights", "graphite-objects", "-o", str(out)]) == 0
    assert "wrote" in capsys.readouterr().out
    session = _session(out)
    assert [o.name for o in session.get_outputs()] == ["descriptors"]
    assert main(["export", "--weights", "no-such-model", "-o", str(tmp_path / "x.onnx")]) == 1


@pytest.mark.slow
def test_the_runtimes_benchmark_times_the_three_on_the_same_patches():
    from graphite_bench.runtimes import compare

    lines = []
    out = compare(seeds=40, repeats=1, log=lines.append)
    assert set(out) == {"plain", "dense torch", "onnxruntime", "setting"} and len(lines) == 3
    assert out["plain"]["ratio_to_plain"] == 1.0 and out["plain"]["max_difference"] == 0.0
    assert out["onnxruntime"]["within_1e5"] > 0.8 and out["setting"]["seeds"] == 40
