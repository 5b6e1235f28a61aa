"""The detector stage: matchability targets, frozen descriptors, a Trainer run that leaves descriptors as they were."""

from __future__ import annotations

import numpy as np
import torch

from graphite_train import TrainConfig
from graphite_train.scenes import ScanDataConfig
from graphite_train.scenes.score_stage import DetectorTrainer, ScanScoreStage, freeze_descriptor, matchability


def test_matchability_is_one_minus_the_distance_ratio():
    anchor = torch.tensor([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
    positive = torch.tensor([[0.9, 0.1], [0.7, 0.7], [-1.0, 0.0]])
    positive = positive / positive.norm(dim=1, keepdim=True)
    allowed = ~torch.eye(3, dtype=torch.bool)
    t_a, t_p = matchability(anchor, positive, ~allowed)
    d = torch.cdist(anchor, positive)
    expected_a = (1 - d.diagonal() / d.masked_fill(~allowed, float("inf")).min(dim=1).values).clamp(min=0)
    expected_p = (1 - d.diagonal() / d.masked_fill(~allowed, float("inf")).min(dim=0).values).clamp(min=0)
    torch.testing.assert_close(t_a, expected_a)
    torch.testing.assert_close(t_p, expected_p)
    assert t_a[2] == 1.0  # identical descriptors: as clear as can be
    assert t_p[1] < 1e-6  # positive 1 lies as near anchor 0 as its own anchor: matching fails


def test_matchability_without_negatives_is_one():
    a = torch.eye(2)
    t_a, t_p = matchability(a, a.flip(0), torch.ones(2, 2, dtype=torch.bool))
    assert (t_a == 1).all() and (t_p == 1).all()


def test_frozen_descriptor_path_gets_no_gradient_and_the_score_does(tmp_path, random_net):
    stage = ScanScoreStage(steps=1, data=ScanDataConfig.tiny(num_scenes=1), batch_size=8)
    stage.prepare(0, tmp_path, progress=False)
    model = type(random_net)(random_net.config, random_net.graph_config)
    model.load_state_dict(random_net.state_dict())
    freeze_descriptor(model.train())
    loss, parts = stage.loss(model, np.random.default_rng(0), torch.device("cpu"))
    assert torch.isfinite(loss) and {"L_S", "L_Vt"} <= set(parts)
    loss.backward()
    assert all(p.grad is None for p in model.trunk.parameters())
    assert all(p.grad is None for p in model.descriptor_head.parameters())
    assert model.score_head.weight.grad.abs().sum() > 0
    assert model.keypoint[0].lins[0].weight.grad.abs().sum() > 0


def test_a_trainer_run_changes_scores_and_keeps_descriptors(tmp_path, random_net):
    from graphite_features.weights import load_weights

    stage = ScanScoreStage(steps=3, data=ScanDataConfig.tiny(num_scenes=1), batch_size=8)
    cfg = TrainConfig.quick(seed=0, model=random_net.config, graph=random_net.graph_config)
    out = tmp_path / "detector.pt"
    DetectorTrainer([stage], cfg, device="cpu", progress=False, init=random_net).run(out, cache_dir=tmp_path)
    tuned, _ = load_weights(out)
    feats = torch.from_numpy(stage.dataset.anchor_feats.astype(np.float32))
    mask = torch.from_numpy(stage.dataset.anchor_mask)
    with torch.inference_mode():
        before, after = (m.eval().forward_patches(feats, mask) for m in (random_net, tuned))
    assert torch.equal(before.descriptors, after.descriptors)
    assert not torch.equal(before.scores, after.scores)
