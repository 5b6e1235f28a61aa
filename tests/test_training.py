"""Training: labels, pose-pair matching, losses, and a --quick run that learns and writes weights."""

import numpy as np
import pytest
import torch
from conftest import data_path

import graphite_features as gf
from graphite_features.network import GraphiteNet
from graphite_features.weights import load_weights
from graphite_train.config import TrainConfig
from graphite_train.corners import generate_corner_views
from graphite_train.flatness import patch_thickness
from graphite_train.losses import carried_values, descriptor_triplet, ratio_triplet, value_triplet
from graphite_train.patch_data import hop_targets
from graphite_train.stage1 import corner_loss, corner_patches, load_or_build_stage1
from graphite_train.stage2 import make_pose_pair, procedural_shape


def test_hop_targets_on_a_chain():
    xyz = np.zeros((1, 6, 6), dtype=np.float32)
    xyz[0, :5, 0] = np.arange(5) * 0.1  # a chain: each point joins only its neighbours
    mask = np.array([[True] * 5 + [False]])
    t = hop_targets(xyz, mask, np.array([2]), edge_factor=1.5)
    np.testing.assert_allclose(t[0], [1 / 3, 1 / 2, 1, 1 / 2, 1 / 3, 0], rtol=1e-6)


def test_hop_targets_unreachable_nodes_are_zero():
    xyz = np.zeros((1, 4, 6), dtype=np.float32)
    xyz[0, :, 0] = [0.0, 0.1, 0.9, 1.0]  # two far-apart pairs
    t = hop_targets(xyz, np.ones((1, 4), dtype=bool), np.array([0]), edge_factor=1.5)
    np.testing.assert_allclose(t[0], [1, 0.5, 0, 0])


def test_corner_patch_labels():
    views = generate_corner_views(8, seed=3)
    data = corner_patches(views, seed=0)
    assert data.feats.shape[:2] == (8, 2) and data.values.shape == data.mask.shape
    for c in range(8):
        for v in range(2):
            vals = data.values[c, v][data.mask[c, v]]
            assert vals.max() == 1.0 and (vals == 1.0).sum() == 1  # exactly one keypoint node
            assert (data.values[c, v][~data.mask[c, v]] == 0).all()
    np.testing.assert_allclose(data.scores, [v.score for v in views])


def test_stage1_cache_round_trip(tmp_path):
    a = load_or_build_stage1(6, seed=1, cache_dir=tmp_path)
    assert len(list(tmp_path.glob("stage1-*.npz"))) == 1
    b = load_or_build_stage1(6, seed=1, cache_dir=tmp_path)
    np.testing.assert_array_equal(a.feats, b.feats)


def test_pose_pair_patches_overlap():
    rng = np.random.default_rng(0)
    pair = None
    while pair is None:
        pair = make_pose_pair(procedural_shape(rng), rng, num_seeds=8)
    a, p = torch.from_numpy(pair.anchor_xyz), torch.from_numpy(pair.positive_xyz)
    am, pm = torch.from_numpy(pair.anchor.mask), torch.from_numpy(pair.positive.mask)
    _, gap = carried_values(torch.zeros(p.shape[:2]), a, p, pm)
    # the true pose brings most anchor nodes next to a positive node (radius units)
    assert (gap[am] < 0.2).float().mean() > 0.8
    assert (a[:, 0].norm(dim=1) < 0.3).all()  # anchor seeds land near the positive seeds


def test_losses():
    assert ratio_triplet(torch.tensor([0.0]), torch.tensor([1.0])).item() == 0.0
    assert abs(ratio_triplet(torch.tensor([1.0]), torch.tensor([1.0])).item() - 0.5) < 1e-6
    a = torch.nn.functional.normalize(torch.randn(6, 8), dim=1)
    eye = torch.eye(6, dtype=torch.bool)
    assert descriptor_triplet(a, a, eye).item() == 0.0
    assert descriptor_triplet(a, a.roll(1, 0), eye).item() > 0.3
    g = torch.Generator().manual_seed(0)
    xyz = torch.rand(2, 400, 3, generator=g) - 0.5
    xyz[..., 2] *= 0.05  # a thin slab, rotated about z: every node keeps neighbours within max_gap
    mask = torch.ones(2, 400, dtype=torch.bool)
    peaky = (-(xyz - xyz[:, :1]).norm(dim=2) * 5).exp()  # a repeatable, distinctive value map
    axis = torch.tensor([[0.0, 0, 1], [0, 0, 1]])
    good = value_triplet(peaky, peaky, xyz, xyz, mask, mask, axis, torch.tensor([2.0, 2.0]))
    flat = value_triplet(torch.full((2, 400), 0.5) + 1e-3 * torch.rand(2, 400, generator=g), torch.full((2, 400), 0.5), xyz, xyz, mask, mask,
                         axis, torch.tensor([2.0, 2.0]))
    assert good.item() < 0.1 < flat.item()


def test_loss_goes_down_on_a_fixed_batch(tmp_path):
    torch.manual_seed(0)
    data = load_or_build_stage1(24, seed=0, cache_dir=tmp_path)
    model = GraphiteNet()
    opt = torch.optim.Adam(model.parameters(), lr=5e-3)
    idx = np.arange(24)
    first = corner_loss(model, data, idx, "cpu", 1.0)[0].item()
    for _ in range(40):
        loss, _ = corner_loss(model, data, idx, "cpu", 1.0)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.8 * first


@pytest.mark.slow
def test_quick_objects_recipe_writes_a_packaged_model(tmp_path):
    from graphite_features.cli import main
    from graphite_features.weights import settings_from_metadata

    out = tmp_path / "quick.pt"
    assert main(["train", "--recipe", "graphite-objects", "--quick", "-q", "-o", str(out), "--mesh-dir", str(data_path("meshes")),
                 "--stage1-steps", "60", "--stage2-steps", "30"]) == 0
    model, meta = load_weights(out)
    assert meta["train"]["stage1_steps"] == 60 and meta["train"]["graph"]["edge_factor"] == 2.0
    assert len(meta["training_meshes"]) == 21 and meta["recipe"] == "graphite-objects"
    assert meta["model"]["name"] == "graphite-objects" and "graphite train --recipe graphite-objects" in meta["command"]
    settings = settings_from_metadata(meta)
    assert (settings.patch_radius_voxels, settings.patch_size, settings.expects_viewpoint) == (10.0, 225, False)
    ext = gf.GraphiteExtractor(weights=out, patch_radius=0.3, patch_size=64)
    assert ext.compute(np.random.default_rng(0).random((200, 3)), seeds=5).descriptors.shape == (5, 32)
    assert not (tmp_path / "quick.pt.ckpt").exists()


@pytest.mark.slow
def test_quick_scans_recipe_packages_its_settings_and_card(tmp_path):
    from graphite_features.cli import main
    from graphite_features.weights import settings_from_metadata
    from graphite_train.recipes import RECIPES

    card = tmp_path / "card.md"
    card.write_text("---\nname: tiny\nversion: 0\nsummary: s\nuse_for: u\ninputs: i\ntrained_on: t\nrecipe: r\nheadline: h\n---\n# tiny\n")
    out = tmp_path / "scans.pt"
    assert main(["train", "--recipe", "graphite-scans", "--quick", "-q", "-o", str(out), "--mesh-dir", str(data_path("meshes")),
                 "--card", str(card), "--cache-dir", str(tmp_path / "cache")]) == 0
    model, meta = load_weights(out)
    recipe = RECIPES["graphite-scans"]
    assert model.config == recipe.config.model and model.graph_config == recipe.config.graph
    settings = settings_from_metadata(meta)
    assert (settings.patch_radius_voxels, settings.patch_size, settings.expects_viewpoint) == (16.0, 128, True)
    assert settings.register_radius_scales == (1.0, 0.75, 0.5)
    assert meta["card"] == card.read_text() and meta["model"]["name"] == "tiny"
    # packaging again with another card changes the card and keeps the network
    card.write_text(card.read_text().replace("version: 0", "version: 1"))
    assert main(["train", "package", str(out), "--recipe", "graphite-scans", "--card", str(card), "--mesh-dir",
                 str(data_path("meshes")), "-o", str(tmp_path / "again.pt")]) == 0
    again, meta2 = load_weights(tmp_path / "again.pt")
    assert meta2["model"]["version"] == "1" and meta2["scan_data"] == meta["scan_data"]
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), again.state_dict().values()))


def test_train_refuses_options_that_its_recipe_does_not_read(capsys, tmp_path):
    from graphite_features.cli import main

    assert main(["train", "--recipe", "graphite-scans", "--stage1-steps", "5", "-o", str(tmp_path / "w.pt"),
                 "--mesh-dir", str(data_path("meshes"))]) == 1
    assert "graphite-objects recipe only" in capsys.readouterr().err
    assert main(["train", "-o", str(tmp_path / "w.pt"), "--mesh-dir", str(tmp_path / "none")]) == 1
    assert "is not a folder of meshes" in capsys.readouterr().err
    assert main(["train", "-o", str(tmp_path / "w.pt"), "--mesh-dir", str(data_path("meshes")), "--card", "nope.md"]) == 1
    assert "--card 'nope.md' does not exist" in capsys.readouterr().err
    assert not (tmp_path / "w.pt").exists()


def test_resumed_run_equals_uninterrupted_run(tmp_path):
    from graphite_train.loop import train

    cfg = TrainConfig.quick(stage="1", stage1_corners=24, stage1_steps=20, checkpoint_every=5, batch_size=8)
    mesh_dir = data_path("meshes")
    train(tmp_path / "a.pt", cfg, mesh_dir=mesh_dir, cache_dir=tmp_path / "cache", progress=False, device="cpu")
    train(tmp_path / "b.pt", cfg, mesh_dir=mesh_dir, cache_dir=tmp_path / "cache", progress=False, device="cpu",
          stop_after=12)
    assert (tmp_path / "b.pt.ckpt").exists() and not (tmp_path / "b.pt").exists()
    train(tmp_path / "b.pt", cfg, mesh_dir=mesh_dir, cache_dir=tmp_path / "cache", progress=False, device="cpu",
          resume=True)
    a, _ = load_weights(tmp_path / "a.pt")
    b, _ = load_weights(tmp_path / "b.pt")
    for k, v in a.state_dict().items():
        torch.testing.assert_close(b.state_dict()[k], v, rtol=0, atol=1e-6)


def test_both_stages_resumed_between_stages_equal_an_uninterrupted_run(tmp_path):
    from graphite_train.loop import train
    from graphite_train.trainer import load_checkpoint

    cfg = TrainConfig.quick(stage1_corners=16, stage1_steps=4, stage2_pairs=4, stage2_steps=3, stage2_seeds=6,
                            num_procedural=2, batch_size=8, checkpoint_every=2)
    kw = dict(mesh_dir=data_path("meshes"), cache_dir=tmp_path / "cache", progress=False, device="cpu")
    train(tmp_path / "a.pt", cfg, **kw)
    train(tmp_path / "b.pt", cfg, stop_after=4, **kw)
    state = load_checkpoint(tmp_path / "b.pt.ckpt", torch.device("cpu"))
    assert (state["stage_index"], state["step"]) == (1, 0)
    history = train(tmp_path / "b.pt", cfg, resume=True, **kw)
    assert set(history["curves"]) == {"corners", "pose_pairs"} and "L_S" in history["curves"]["pose_pairs"][0]
    a, meta_a = load_weights(tmp_path / "a.pt")
    b, meta_b = load_weights(tmp_path / "b.pt")
    for k, v in a.state_dict().items():
        torch.testing.assert_close(b.state_dict()[k], v, rtol=0, atol=0)
    assert meta_a["final_losses"] == meta_b["final_losses"] and meta_b["training_meshes"] == meta_a["training_meshes"]


def test_descriptor_triplet_skips_unused_anchors_but_keeps_their_positives_as_negatives():
    a = torch.nn.functional.normalize(torch.randn(6, 8, generator=torch.Generator().manual_seed(1)), dim=1)
    p = torch.nn.functional.normalize(a + 0.3 * torch.randn(6, 8, generator=torch.Generator().manual_seed(2)), dim=1)
    eye = torch.eye(6, dtype=torch.bool)
    use = torch.tensor([False, True, True, True, True, True])
    d_pos = (a - p).norm(dim=1)
    d_neg = torch.cdist(a, p).masked_fill(eye, float("inf")).min(dim=1).values
    expected = (d_pos / (d_pos + d_neg))[1:].mean()
    assert descriptor_triplet(a, p, eye, use_anchor=use).item() == pytest.approx(expected.item(), rel=1e-6)
    assert descriptor_triplet(a, p, eye).item() != pytest.approx(expected.item(), rel=1e-4)
    # positive 0 as the hardest negative of anchor 1: it must still count
    near = p.clone()
    near[0] = a[1]
    harder = descriptor_triplet(a, near, eye, use_anchor=use).item()
    assert harder > descriptor_triplet(a, p, eye, use_anchor=use).item()
    assert descriptor_triplet(a, p, eye, use_anchor=torch.zeros(6, dtype=torch.bool)).item() == 0.0


def test_patch_thickness_of_planes_corners_and_masked_slots():
    rng = np.random.default_rng(0)
    plane = np.zeros((200, 6), np.float32)
    plane[:, :2] = rng.uniform(-1, 1, (200, 2))
    plane[:, 2] = rng.normal(0.0, 0.01, 200)
    corner = plane.copy()
    corner[100:, [1, 2]] = corner[100:, [2, 1]]  # half the points on a perpendicular plane
    corner[100:, 2] = np.abs(corner[100:, 2])
    feats = np.stack([plane, corner, plane.copy()])
    mask = np.ones((3, 200), dtype=bool)
    mask[2, 150:] = False
    feats[2, 150:, :3] = 50.0  # garbage in masked slots must not count
    t = patch_thickness(feats, mask)
    assert t[0] == pytest.approx(0.01, rel=0.2)
    assert t[1] > 0.2
    assert t[2] == pytest.approx(patch_thickness(feats[2:, :150], mask[2:, :150])[0], rel=1e-5)
    assert t[2] < 0.02
    np.testing.assert_allclose(patch_thickness(feats.astype(np.float16), mask, chunk=1), t, rtol=0.05, atol=1e-3)
    few = np.zeros_like(mask)
    few[:, :2] = True
    np.testing.assert_array_equal(patch_thickness(feats, few), 0.0)


