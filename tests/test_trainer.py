"""The Trainer: stages in order, checkpoints read with weights_only=True, exact resume from any checkpoint."""

from __future__ import annotations

import sys

import numpy as np
import pytest
import torch

from graphite_features import cli
from graphite_features.errors import InvalidArgumentError, WeightsError
from graphite_features.weights import load_weights
from graphite_train import trainer as trainer_module
from graphite_train.config import TrainConfig
from graphite_train.trainer import Stage, Trainer, checkpoint_path, load_checkpoint


class ToyStage:
    """A stage on 16 fixed random patches: score towards a target, first descriptor entry towards 0."""

    def __init__(self, name: str, steps: int) -> None:
        self.name, self.steps, self.prepared = name, steps, 0
        self.metadata: dict = {}

    def prepare(self, seed, cache_dir, progress):
        rng = np.random.default_rng([seed, len(self.name)])
        self.feats = torch.from_numpy(rng.normal(size=(16, 12, 6)).astype(np.float32))
        self.target = torch.from_numpy(rng.uniform(size=16).astype(np.float32))
        self.prepared += 1
        self.metadata = {f"{self.name}_prepared": True}

    def loss(self, model, rng, device):
        idx = torch.from_numpy(rng.choice(16, size=4, replace=False))
        out = model.forward_patches(self.feats[idx].to(device), torch.ones(4, 12, dtype=torch.bool, device=device))
        l_s = ((out.scores - self.target[idx].to(device)) ** 2).mean()
        l_d = (out.descriptors[:, 0] ** 2).mean()
        return l_s + l_d, {"L_S": l_s.item(), "L_D": l_d.item()}


CFG = TrainConfig(seed=3, checkpoint_every=2, lr=1e-2)


def _stages():
    return [ToyStage("a", 6), ToyStage("b", 5)]


def _run(out, *, config=CFG, stages=None, **kw):
    stages = stages or _stages()
    return Trainer(stages, config, device="cpu", progress=False).run(out, cache_dir=out.parent / "cache", **kw), stages


def _assert_same_weights(a_path, b_path):
    a, meta_a = load_weights(a_path)
    b, meta_b = load_weights(b_path)
    for k, v in a.state_dict().items():
        torch.testing.assert_close(b.state_dict()[k], v, rtol=0, atol=0)
    assert meta_a["final_losses"] == meta_b["final_losses"]
    return meta_b


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "ref.pt"
    history, _ = _run(out)
    return out, history


def test_toy_stage_satisfies_the_protocol():
    assert isinstance(ToyStage("a", 1), Stage)


def test_uninterrupted_run_writes_weights_and_history(reference):
    out, history = reference
    assert out.is_file() and not checkpoint_path(out).exists()
    assert [c["step"] for c in history["curves"]["a"]] == [0] and set(history["curves"]) == {"a", "b"}
    assert set(history["seconds"]) == {"data", "a", "b"}
    _, meta = load_weights(out)
    assert meta["a_prepared"] and meta["b_prepared"] and meta["train"]["seed"] == 3
    assert set(meta["final_losses"]) == {"L_S", "L_D"}


@pytest.mark.parametrize(("stop_after", "where"), [(3, (0, 3)), (6, (1, 0)), (8, (1, 2))],
                         ids=["mid-stage", "between-stages", "mid-last-stage"])
def test_resume_from_a_checkpoint_equals_an_uninterrupted_run(tmp_path, reference, stop_after, where):
    out = tmp_path / "w.pt"
    _run(out, stop_after=stop_after)
    assert not out.exists()
    state = torch.load(checkpoint_path(out), weights_only=True)  # plain data only
    assert (state["stage_index"], state["step"]) == where
    history, stages = _run(out, resume=True)
    assert [s.prepared for s in stages] == ([1, 1] if where[0] == 0 else [0, 1])  # finished stages need no data
    meta = _assert_same_weights(reference[0], out)
    assert meta["b_prepared"]
    assert history["curves"] == reference[1]["curves"]
    assert not checkpoint_path(out).exists()


def test_resume_from_the_checkpoint_after_the_last_stage(tmp_path, reference, monkeypatch):
    out = tmp_path / "w.pt"

    def crash(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(trainer_module, "save_weights", crash)
    with pytest.raises(OSError, match="disk full"):
        _run(out)
    state = load_checkpoint(checkpoint_path(out), torch.device("cpu"))
    assert (state["stage_index"], state["step"]) == (2, 0)
    monkeypatch.undo()
    _, stages = _run(out, resume=True)
    assert [s.prepared for s in stages] == [0, 0]
    meta = _assert_same_weights(reference[0], out)
    assert meta["a_prepared"] and meta["b_prepared"]  # stage metadata survives in the checkpoint


def test_resume_without_a_checkpoint_starts_afresh(tmp_path, reference):
    out = tmp_path / "w.pt"
    _run(out, resume=True)
    _assert_same_weights(reference[0], out)


def test_resume_with_other_settings_is_refused(tmp_path):
    out = tmp_path / "w.pt"
    _run(out, stop_after=3)
    with pytest.raises(InvalidArgumentError, match="other settings"):
        _run(out, config=TrainConfig(seed=3, checkpoint_every=2, lr=5e-3), resume=True)
    with pytest.raises(InvalidArgumentError, match="other settings"):
        _run(out, stages=[ToyStage("a", 6)], resume=True)


def test_a_foreign_checkpoint_is_refused(tmp_path):
    out = tmp_path / "w.pt"
    torch.save({"model": {}}, checkpoint_path(out))
    with pytest.raises(WeightsError, match="not a graphite training checkpoint"):
        _run(out, resume=True)
    checkpoint_path(out).write_bytes(b"not a checkpoint")
    with pytest.raises(WeightsError, match="cannot read checkpoint"):
        _run(out, resume=True)


def test_stage_names_must_be_unique():
    with pytest.raises(InvalidArgumentError, match="unique"):
        Trainer([ToyStage("a", 1), ToyStage("a", 1)], CFG, device="cpu")


def test_train_config_validates():
    with pytest.raises(InvalidArgumentError, match="stage"):
        TrainConfig(stage="3")
    with pytest.raises(InvalidArgumentError, match="batch_size"):
        TrainConfig(batch_size=0)


def test_train_without_the_trainer_package_names_what_to_install(monkeypatch, capsys):
    for name in [m for m in sys.modules if m == "graphite_train" or m.startswith("graphite_train.")]:
        monkeypatch.setitem(sys.modules, name, None)
    monkeypatch.setitem(sys.modules, "graphite_train", None)
    status = cli.main(["train", "-o", "w.pt", "--mesh-dir", "."])
    err = capsys.readouterr().err
    assert status != 0
    assert "graphite_train package, which is not installed" in err and "pip install -e ./training" in err
    assert len(err.strip().splitlines()) == 1


def test_cache_entries_written_side_by_side_both_land(tmp_path):
    # Two training runs sharing runs/cache may build the same entry at once.
    from concurrent.futures import ThreadPoolExecutor

    from graphite_train.cache import save_npz_atomic

    path = tmp_path / "cache" / "entry.npz"
    arrays = {"a": np.arange(200_000, dtype=np.float32), "b": np.ones((3, 4))}
    with ThreadPoolExecutor(4) as pool:
        for f in [pool.submit(save_npz_atomic, path, **arrays) for _ in range(8)]:
            f.result()
    with np.load(path) as z:
        np.testing.assert_array_equal(z["a"], arrays["a"])
        np.testing.assert_array_equal(z["b"], arrays["b"])
    assert sorted(p.name for p in path.parent.iterdir()) == ["entry.npz"]


def test_generator_options_build_the_config_or_exit_with_its_message(capsys):
    import argparse

    from graphite_train.scenes import ScanDataConfig
    from graphite_train.scenes.options import add_generator_options, generator_config

    p = argparse.ArgumentParser()
    add_generator_options(p, scenes=7)
    cfg = generator_config(p, p.parse_args(["--frames", "12", "--drift", "0.001", "0.05", "--clutter", "50", "100"]), frame="toldi")
    assert cfg == ScanDataConfig(num_scenes=7, frames_per_fragment=12, drift=(0.001, 0.05), clutter=(50, 100), frame="toldi")
    assert generator_config(p, p.parse_args([])) == ScanDataConfig(num_scenes=7)
    realistic = generator_config(p, p.parse_args(["--resolution", "320", "240", "--depth-bias", "0.001", "0.005"]))
    assert (realistic.width, realistic.height, realistic.depth_bias) == (320, 240, (0.001, 0.005))
    assert generator_config(p, p.parse_args(["--room-kinds", "kitchen", "hotel"])).room_kinds == ("kitchen", "hotel")
    with pytest.raises(SystemExit) as exit_info:
        generator_config(p, p.parse_args(["--clutter", "50", "10"]))
    assert exit_info.value.code == 2 and "clutter must be a range" in capsys.readouterr().err
