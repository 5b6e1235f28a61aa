"""Weights files: round trip, and every kind of broken file gives a WeightsError naming it."""

import numpy as np
import pytest
import torch

import graphite_features as gf
from graphite_features.errors import InvalidArgumentError, WeightsError
from graphite_features.network import GraphConfig, GraphiteNet, ModelConfig
from graphite_features.weights import FORMAT_VERSION, load_weights, save_weights


@pytest.fixture()
def saved(tmp_path, random_net):
    return save_weights(random_net, tmp_path / "w.pt", metadata={"seed": 7})


def test_round_trip(saved, random_net, duck_cloud):
    model, meta = load_weights(saved)
    assert meta == {"seed": 7} and not model.training
    for k, v in random_net.state_dict().items():
        torch.testing.assert_close(model.state_dict()[k], v, rtol=0, atol=0)
    a = gf.GraphiteExtractor(weights=saved, patch_radius=0.3, patch_size=64).compute(duck_cloud, seeds=20)
    b = gf.GraphiteExtractor(weights=random_net, patch_radius=0.3, patch_size=64).compute(duck_cloud, seeds=20)
    np.testing.assert_array_equal(a.descriptors, b.descriptors)


def test_config_is_saved_with_the_weights(tmp_path):
    torch.manual_seed(0)
    small = GraphiteNet(ModelConfig(trunk=((4, 1), (8, 2)), keypoint=((4, 1), (1, 1)), score_layer=0, descriptor_dim=16))
    model, _ = load_weights(save_weights(small, tmp_path / "small.pt"))
    assert model.config == small.config and model.config.descriptor_dim == 16


def test_missing_file(tmp_path):
    with pytest.raises(WeightsError, match="does not exist") as e:
        load_weights(tmp_path / "nope.pt")
    assert "nope.pt" in str(e.value)


def test_empty_file(tmp_path):
    (tmp_path / "empty.pt").write_bytes(b"")
    with pytest.raises(WeightsError, match="empty.pt.*empty"):
        load_weights(tmp_path / "empty.pt")


def test_truncated_file(saved):
    data = saved.read_bytes()
    saved.write_bytes(data[: len(data) // 2])
    with pytest.raises(WeightsError, match="corrupt or truncated"):
        load_weights(saved)


def test_garbage_file(tmp_path):
    (tmp_path / "junk.pt").write_bytes(b"\x00not a torch file" * 100)
    with pytest.raises(WeightsError, match="junk.pt"):
        load_weights(tmp_path / "junk.pt")


def _rewrite(path, **changes):
    payload = torch.load(path, weights_only=True)
    payload.update(changes)
    torch.save(payload, path)


def test_other_format_version(saved):
    _rewrite(saved, format_version=FORMAT_VERSION + 1)
    with pytest.raises(WeightsError, match="format version"):
        load_weights(saved)


def test_checksum_catches_modified_weights(saved):
    payload = torch.load(saved, weights_only=True)
    payload["state_dict"]["trunk.0.bias"] += 1.0
    torch.save(payload, saved)
    with pytest.raises(WeightsError, match="checksum"):
        load_weights(saved)


def test_different_architecture(saved):
    cfg = ModelConfig().to_dict()
    cfg["descriptor_dim"] = 16  # state dict no longer fits
    _rewrite(saved, model_config=cfg)
    with pytest.raises(WeightsError, match="architecture"):
        load_weights(saved)


def test_not_a_weights_file(tmp_path):
    torch.save({"hello": 1}, tmp_path / "other.pt")
    with pytest.raises(WeightsError, match="not a graphite-features weights file"):
        load_weights(tmp_path / "other.pt")


def test_graph_rule_travels_with_the_weights(tmp_path):
    torch.manual_seed(0)
    net = GraphiteNet(graph=GraphConfig(edge_factor=3.0))
    model, _ = load_weights(save_weights(net, tmp_path / "g.pt"))
    assert model.graph_config == GraphConfig(edge_factor=3.0)
    ext = gf.GraphiteExtractor(weights=tmp_path / "g.pt")
    assert ext.model.graph_config.edge_factor == 3.0


def test_format_1_files_keep_their_graph_rule_in_metadata(saved):
    payload = torch.load(saved, weights_only=True)
    payload.pop("graph_config")
    payload["format_version"] = 1
    payload["metadata"] = {"edge_factor": 2.5}
    torch.save(payload, saved)
    model, meta = load_weights(saved)
    assert model.graph_config.edge_factor == 2.5 and meta == {"edge_factor": 2.5}


def test_bundled_models_load_with_their_graph_rules():
    model, meta = load_weights()  # the default model
    assert model.graph_config == GraphConfig(frame="toldi", sampling="spread") and meta["model"]["name"] == "graphite-scans"
    assert "command" in meta and "train_scan.py" in meta["command"]
    model, meta = load_weights("graphite-objects")
    assert model.graph_config == GraphConfig() and "train" in meta


def test_frame_and_sampling_rules_travel_with_the_weights_and_old_files_read_as_before(tmp_path, saved):
    torch.manual_seed(0)
    save_weights(GraphiteNet(graph=GraphConfig(frame="toldi", sampling="spread")), tmp_path / "t.pt")
    g = gf.GraphiteExtractor(weights=tmp_path / "t.pt").model.graph_config
    assert (g.frame, g.sampling) == ("toldi", "spread")
    payload = torch.load(saved, weights_only=True)
    for name in ("frame", "sampling"):  # a file written before the fields existed
        payload["graph_config"].pop(name, None)
    torch.save(payload, saved)
    g = load_weights(saved)[0].graph_config
    assert (g.frame, g.sampling) == ("shot", "nearest")
    with pytest.raises(InvalidArgumentError, match="frame"):
        GraphConfig(frame="pca")
    with pytest.raises(InvalidArgumentError, match="sampling"):
        GraphConfig(sampling="random")
