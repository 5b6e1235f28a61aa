"""The distillation stage: the teacher's patches are the student's seeds, L_KD, and its refusals."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from graphite_features.errors import InvalidArgumentError
from graphite_train.scenes import DistillStage, ScanDataConfig
from graphite_train.scenes.distill import check_same_seeds, describe_patches


def _copy(net):
    model = type(net)(net.config, net.graph_config)
    model.load_state_dict(net.state_dict())
    return model


@pytest.fixture(scope="module")
def distill_stage(tmp_path_factory, random_net):
    """A tiny 48-member student set taught by the random network on 64-member patches of the same seeds."""
    stage = DistillStage(steps=2, data=ScanDataConfig.tiny(num_scenes=1, patch_size=48), batch_size=8,
                         teacher=random_net, teacher_patch_size=64)
    stage.prepare(0, tmp_path_factory.mktemp("distill"), progress=False)
    return stage


def test_teacher_describes_every_patch_pair_of_the_same_seeds(distill_stage):
    s = len(distill_stage.dataset)
    assert distill_stage.teacher_anchor.shape == distill_stage.teacher_positive.shape
    assert distill_stage.teacher_anchor.shape[0] == s and distill_stage.teacher_anchor.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(distill_stage.teacher_anchor, axis=1), 1.0, atol=1e-5)
    meta = distill_stage.metadata["distill"]
    assert meta["teacher_patch_size"] == 64 and meta["distill_weight"] == 1.0 and len(meta["teacher_sha256"]) == 64


def test_distill_loss_adds_the_teacher_term_and_trains_the_student(distill_stage, random_net):
    student = _copy(random_net).train()
    loss, parts = distill_stage.loss(student, np.random.default_rng(0), torch.device("cpu"))
    assert set(parts) == {"L_D", "L_Vt", "L_KD"} and parts["L_KD"] > 1e-3
    plain, _ = dataclasses.replace(distill_stage, distill_weight=3.0).loss(student, np.random.default_rng(0), torch.device("cpu"))
    # same batch (same rng), so the totals differ by exactly the extra weight on L_KD
    assert float((plain - loss).detach()) == pytest.approx(2.0 * parts["L_KD"], rel=1e-4)
    loss.backward()
    assert student.descriptor_head[0].weight.grad.abs().sum() > 0


def test_a_student_that_is_its_teacher_on_the_same_patches_has_no_distillation_loss(tmp_path, random_net):
    stage = DistillStage(steps=1, data=ScanDataConfig.tiny(num_scenes=1), batch_size=8, teacher=random_net,
                         teacher_patch_size=ScanDataConfig.tiny().patch_size)
    stage.prepare(0, tmp_path, progress=False)
    _, parts = stage.loss(_copy(random_net).eval(), np.random.default_rng(0), torch.device("cpu"))
    assert parts["L_KD"] < 1e-8


def test_describe_patches_matches_one_forward_pass_and_keeps_the_mode(distill_stage, random_net):
    d = distill_stage.dataset
    net = _copy(random_net).train()
    got = describe_patches(net, d.anchor_feats[:20], d.anchor_mask[:20], batch=7)
    with torch.no_grad():
        want = net.eval().forward_patches(torch.from_numpy(d.anchor_feats[:20].astype(np.float32)),
                                          torch.from_numpy(d.anchor_mask[:20]), keypoints=False).descriptors.numpy()
    np.testing.assert_allclose(got, want, atol=1e-5)
    net.train()
    describe_patches(net, d.anchor_feats[:4], d.anchor_mask[:4])
    assert net.training


def test_sets_of_other_seeds_are_refused(distill_stage):
    d = distill_stage.dataset
    moved = dataclasses.replace(d, seeds_world=d.seeds_world + np.float32(0.01))
    with pytest.raises(RuntimeError, match="differ in 'seeds_world'"):
        check_same_seeds(d, moved)
    shorter = dataclasses.replace(d, scene=d.scene[:-1])
    with pytest.raises(RuntimeError, match="patch pairs"):
        check_same_seeds(d, shorter)


def test_distill_stage_refuses_bad_settings():
    with pytest.raises(InvalidArgumentError, match="needs a teacher"):
        DistillStage(steps=1)
    with pytest.raises(InvalidArgumentError, match="distill_weight must be positive"):
        DistillStage(steps=1, teacher="graphite-scans", distill_weight=0.0)
    with pytest.raises(InvalidArgumentError, match="teacher_patch_size"):
        DistillStage(steps=1, teacher="graphite-scans", teacher_patch_size=2)


def test_distill_stage_runs_in_the_trainer_and_records_its_teacher(tmp_path, random_net):
    from graphite_features.weights import load_weights
    from graphite_train import TrainConfig, Trainer

    stage = DistillStage(steps=3, data=ScanDataConfig.tiny(num_scenes=1, patch_size=48), batch_size=8,
                         teacher=random_net, teacher_patch_size=64)
    out = tmp_path / "student.pt"
    Trainer([stage], TrainConfig.quick(seed=0), device="cpu", progress=False).run(out, cache_dir=tmp_path)
    _, metadata = load_weights(out)
    assert set(metadata["final_losses"]) == {"L_D", "L_Vt", "L_KD"}
    assert metadata["distill"]["teacher_patch_size"] == 64


@pytest.mark.slow
@pytest.mark.parametrize("args, message", [
    (["--variant", "mixed", "--teacher", "graphite-scans", "--distill-weight", "2"],
     "--teacher, --distill-weight: read by --variant distill only"),
    (["--variant", "distill", "--teacher-patch-size", "0"], "teacher_patch_size must be at least 4"),
])
def test_train_scan_refuses_distill_options_where_they_do_not_apply(tmp_path, args, message):
    import subprocess

    script = Path(__file__).resolve().parents[1] / "training" / "scripts" / "train_scan.py"
    run = subprocess.run([sys.executable, str(script), *args, "-o", str(tmp_path / "out.pt")],
                         capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert run.returncode == 2
    assert message in run.stderr
    assert not (tmp_path / "out.pt").exists()
