"""The training loop for both stages: seeded, resumable, CPU by default, a GPU when present."""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from graphite_bench.protocols import split_meshes
from graphite_features.config import GraphConfig, ModelConfig
from graphite_features.device import resolve_device
from graphite_features.model import GraphiteNet
from graphite_features.weights import save_weights

from .losses import descriptor_triplet, masked_mse, value_triplet
from .stage1 import CornerPatchSet, load_or_build_stage1
from .stage2 import PosePairPatches, make_pose_pair, training_shapes


@dataclass(frozen=True)
class TrainConfig:
    """Everything that determines a training run (saved in the weights' metadata).

    Attributes:
        stage: "1", "2" or "both".
        stage1_corners / stage1_steps: corner pairs generated and optimiser steps of stage 1.
        stage2_pairs / stage2_steps / stage2_seeds: pose pairs, steps and matched patches per pair.
        num_procedural: procedural shapes added to the training meshes in stage 2.
        held_out_fraction: share of the mesh folder kept out of training (evaluation.split_meshes).
        batch_size: patch pairs per step. lr / weight_decay: AdamW, cosine decay per stage.
        stage2_score_replay: weight of the stage-1 score loss replayed during stage 2 (the score
            has no stage-2 target; replay keeps it calibrated).
        margin: triplet margin m. seed: the single seed of data, initialisation and batches.
        patch_size: n. checkpoint_every: steps between checkpoints.
    """

    stage: str = "both"
    stage1_corners: int = 12000
    stage1_steps: int = 4000
    stage2_pairs: int = 1200
    stage2_steps: int = 4000
    stage2_seeds: int = 24
    num_procedural: int = 60
    held_out_fraction: float = 0.25
    batch_size: int = 64
    lr: float = 2e-3
    weight_decay: float = 1e-5
    stage2_score_replay: float = 0.5
    margin: float = 1.0
    seed: int = 0
    patch_size: int = 225
    checkpoint_every: int = 500
    model: ModelConfig = field(default_factory=ModelConfig)
    graph: GraphConfig = field(default_factory=GraphConfig)

    @classmethod
    def quick(cls, **changes) -> TrainConfig:
        """A few hundred steps on small data: for tests and smoke runs."""
        base = dict(stage1_corners=96, stage1_steps=150, stage2_pairs=12, stage2_steps=100, num_procedural=4,
                    batch_size=24, checkpoint_every=100, stage2_seeds=12)
        return cls(**{**base, **changes})


def _to(device, *arrays):
    return [torch.from_numpy(np.ascontiguousarray(a)).to(device) for a in arrays]


def _trim(mask: np.ndarray, *arrays):
    """Cut padded arrays (..., P, ...) to the widest valid patch in ``mask`` (B, P)."""
    width = max(int(mask.sum(axis=1).max()), 1)
    return [a[:, :width] for a in (mask, *arrays)]


@dataclass
class _Stage2Set:
    anchor_feats: np.ndarray
    anchor_mask: np.ndarray
    anchor_xyz: np.ndarray
    pos_feats: np.ndarray
    pos_mask: np.ndarray
    pos_xyz: np.ndarray
    pos_axis: np.ndarray
    seeds_q: np.ndarray
    pair_id: np.ndarray

    def __len__(self) -> int:
        return len(self.pair_id)


def _pad(arr: np.ndarray, width: int) -> np.ndarray:
    out = np.zeros((arr.shape[0], width) + arr.shape[2:], dtype=arr.dtype)
    out[:, : arr.shape[1]] = arr
    return out


def build_stage2(cfg: TrainConfig, mesh_dir: Path, progress: bool) -> tuple[_Stage2Set, list[str]]:
    """Generate the stage-2 pose pairs in memory (deterministic from ``cfg.seed``)."""
    train_paths, _ = split_meshes(mesh_dir, held_out_fraction=cfg.held_out_fraction, seed=0)
    shapes = training_shapes(train_paths, cfg.num_procedural, seed=cfg.seed + 17)
    rng = np.random.default_rng(cfg.seed + 29)
    pairs: list[PosePairPatches] = []
    bar = tqdm(total=cfg.stage2_pairs, desc="stage 2 data", disable=not progress, leave=False)
    while len(pairs) < cfg.stage2_pairs:
        pair = make_pose_pair(shapes[int(rng.integers(len(shapes)))], rng, num_seeds=cfg.stage2_seeds,
                              patch_size=cfg.patch_size)
        if pair is not None:
            pairs.append(pair)
            bar.update(1)
    bar.close()
    w = cfg.patch_size
    cat = lambda get: np.concatenate([_pad(get(p), w) for p in pairs])  # noqa: E731
    data = _Stage2Set(
        anchor_feats=cat(lambda p: p.anchor.feats), anchor_mask=cat(lambda p: p.anchor.mask),
        anchor_xyz=cat(lambda p: p.anchor_xyz), pos_feats=cat(lambda p: p.positive.feats),
        pos_mask=cat(lambda p: p.positive.mask), pos_xyz=cat(lambda p: p.positive_xyz),
        pos_axis=np.concatenate([p.positive_frames[:, :, 2] for p in pairs]).astype(np.float32),
        seeds_q=np.concatenate([p.seeds_q for p in pairs]),
        pair_id=np.concatenate([np.full(len(p.seeds_q), i) for i, p in enumerate(pairs)]),
    )
    return data, [p.name for p in train_paths]


def stage1_loss(model, data: CornerPatchSet, idx: np.ndarray, edge_factor: float, device, margin: float):
    """L_D + L_V + L_S on corner pairs ``idx``; returns (total, parts dict)."""
    b = len(idx)
    feats = data.feats[idx].reshape(2 * b, *data.feats.shape[2:])
    mask, feats, values = _trim(data.mask[idx].reshape(2 * b, -1), feats, data.values[idx].reshape(2 * b, -1))
    feats_t, mask_t, values_t = _to(device, feats, mask, values)
    score_t = torch.from_numpy(np.repeat(data.scores[idx], 2)).to(device)
    out = model.forward_patches(feats_t, mask_t)
    d = out.descriptors.view(b, 2, -1)
    l_d = descriptor_triplet(d[:, 0], d[:, 1], torch.eye(b, dtype=torch.bool, device=device), margin)
    l_v = masked_mse(out.values, values_t, mask_t.float())
    l_s = ((out.scores - score_t) ** 2).mean()
    return l_d + l_v + l_s, {"L_D": l_d.item(), "L_V": l_v.item(), "L_S": l_s.item()}


def stage2_loss(model, data: _Stage2Set, idx: np.ndarray, edge_factor: float, device, margin: float, rng):
    """L_D + value triplet on pose pairs ``idx``; returns (total, parts dict)."""
    b = len(idx)
    am, af, ax = _trim(data.anchor_mask[idx], data.anchor_feats[idx], data.anchor_xyz[idx])
    pm, pf, px = _trim(data.pos_mask[idx], data.pos_feats[idx], data.pos_xyz[idx])
    width = max(am.shape[1], pm.shape[1])
    feats = np.concatenate([_pad(af, width), _pad(pf, width)])
    mask = np.concatenate([_pad(am, width), _pad(pm, width)])
    feats_t, mask_t = _to(device, feats, mask)
    out = model.forward_patches(feats_t, mask_t)
    pair = data.pair_id[idx]
    seeds = data.seeds_q[idx]
    close = np.linalg.norm(seeds[:, None] - seeds[None], axis=2) < 1.5  # overlapping patches are no negatives
    not_neg = torch.from_numpy((pair[:, None] == pair[None]) & close).to(device)
    l_d = descriptor_triplet(out.descriptors[:b], out.descriptors[b:], not_neg, margin)
    angle = torch.from_numpy(rng.uniform(np.pi / 3, 5 * np.pi / 3, b).astype(np.float32)).to(device)
    ax_t, px_t, am_t, pm_t, axis_t = _to(device, ax, px, am, pm, data.pos_axis[idx])
    l_v = value_triplet(out.values[:b, : am.shape[1]], out.values[b:, : pm.shape[1]], ax_t, px_t, am_t, pm_t,
                        axis_t, angle, margin)
    return l_d + l_v, {"L_D": l_d.item(), "L_Vt": l_v.item()}


def _schedule(optimizer, steps: int):
    return torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(s / max(steps, 1), 1.0))))


def train(output: str | Path, config: TrainConfig | None = None, *, mesh_dir: str | Path, cache_dir: str | Path | None = None,
          device: str = "auto", resume: bool = False, progress: bool = True, stop_after: int | None = None) -> dict:
    """Train GraphiteNet (stage 1, stage 2 or both) and write a weights file to ``output``.

    Args:
        output: weights file to write; its checkpoint is ``output`` + ".ckpt".
        config: TrainConfig (default: the full run that made the bundled weights).
        mesh_dir: folder of stage-2 meshes (``../shared/data/meshes``); a held-out share is kept out.
        cache_dir: where the stage-1 data set is cached (default: beside ``output``).
        device: "auto" (a GPU when present), "cpu" or "cuda".
        resume: continue from the checkpoint if one exists.
        progress: show tqdm progress bars with the running losses.
        stop_after: stop after this many optimiser steps in this call, leaving a checkpoint and no
            weights file (continue with ``resume=True``). Batches are drawn from a generator seeded
            by (seed, stage, step), so a resumed run ends with the same weights as an
            uninterrupted one.

    Returns:
        History dict: per-stage loss curves (every 10 steps), seconds, held-in mesh names.
    """
    cfg = config or TrainConfig()
    if cfg.stage not in ("1", "2", "both"):
        raise ValueError(f"stage must be '1', '2' or 'both', got {cfg.stage!r}")
    output = Path(output)
    ckpt_path = output.with_name(output.name + ".ckpt")
    cache_dir = Path(cache_dir) if cache_dir else output.parent / "cache"
    dev = resolve_device(device)
    torch.manual_seed(cfg.seed)
    model = GraphiteNet(cfg.model, cfg.graph).to(dev)
    edge_factor = cfg.graph.edge_factor
    stages = {"1": ["1"], "2": ["2"], "both": ["1", "2"]}[cfg.stage]
    history: dict = {"config": _plain(cfg), "curves": {}, "seconds": {}}
    state = {"stage_index": 0, "step": 0}
    if resume and ckpt_path.is_file():
        ckpt = torch.load(ckpt_path, map_location=dev, weights_only=False)
        model.load_state_dict(ckpt["model"])
        state = {"stage_index": ckpt["stage_index"], "step": ckpt["step"]}
        history = ckpt["history"]
    t_start = time.perf_counter()
    stage1 = None
    steps_done = 0
    if "1" in stages or cfg.stage2_score_replay > 0:
        stage1 = load_or_build_stage1(cfg.stage1_corners, cfg.seed, cache_dir, cfg.patch_size)
    stage2, held_in = (build_stage2(cfg, Path(mesh_dir), progress) if "2" in stages else (None, []))
    history["training_meshes"] = held_in
    history["seconds"]["data"] = time.perf_counter() - t_start
    for si in range(state["stage_index"], len(stages)):
        stage = stages[si]
        steps = cfg.stage1_steps if stage == "1" else cfg.stage2_steps
        optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        scheduler = _schedule(optimizer, steps)
        start = 0
        if resume and ckpt_path.is_file() and si == state["stage_index"] and state["step"] > 0:
            optimizer.load_state_dict(ckpt["optimizer"])
            scheduler.load_state_dict(ckpt["scheduler"])
            start = state["step"]
        curve = history["curves"].setdefault(stage, [])
        t0 = time.perf_counter()
        bar = tqdm(range(start, steps), desc=f"stage {stage}", disable=not progress, initial=start, total=steps)
        running: dict[str, float] = {}
        model.train()
        for step in bar:
            if stop_after is not None and steps_done >= stop_after:
                _checkpoint(ckpt_path, model, optimizer, scheduler, si, step, history)
                bar.close()
                return history
            steps_done += 1
            rng = np.random.default_rng([cfg.seed, si, step])
            if stage == "1":
                idx = rng.choice(len(stage1), size=min(cfg.batch_size, len(stage1)), replace=False)
                loss, parts = stage1_loss(model, stage1, idx, edge_factor, dev, cfg.margin)
            else:
                idx = rng.choice(len(stage2), size=min(cfg.batch_size, len(stage2)), replace=False)
                loss, parts = stage2_loss(model, stage2, idx, edge_factor, dev, cfg.margin, rng)
                if cfg.stage2_score_replay > 0 and stage1 is not None:
                    ridx = rng.choice(len(stage1), size=min(cfg.batch_size // 2, len(stage1)), replace=False)
                    _, rparts_loss = _score_replay(model, stage1, ridx, edge_factor, dev)
                    loss = loss + cfg.stage2_score_replay * rparts_loss
                    parts["L_S"] = rparts_loss.item()
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
            optimizer.step()
            scheduler.step()
            for k, v in parts.items():
                running[k] = v if k not in running else 0.95 * running[k] + 0.05 * v
            if step % 10 == 0:
                curve.append({"step": step, "loss": float(loss.item()), **parts})
                bar.set_postfix({k: f"{v:.3f}" for k, v in running.items()})
            if (step + 1) % cfg.checkpoint_every == 0 and step + 1 < steps:
                _checkpoint(ckpt_path, model, optimizer, scheduler, si, step + 1, history)
        history["seconds"][f"stage{stage}"] = history["seconds"].get(f"stage{stage}", 0.0) + time.perf_counter() - t0
        _checkpoint(ckpt_path, model, None, None, si + 1, 0, history)
    model.eval().cpu()
    history["final_running_losses"] = running if stages else {}
    save_weights(model, output, metadata={"train": history["config"],
                                          "seconds": history["seconds"], "training_meshes": held_in,
                                          "final_losses": history.get("final_running_losses", {})})
    ckpt_path.unlink(missing_ok=True)
    return history


def _score_replay(model, data: CornerPatchSet, idx, edge_factor, device):
    b = len(idx)
    feats = data.feats[idx].reshape(2 * b, *data.feats.shape[2:])
    mask, feats = _trim(data.mask[idx].reshape(2 * b, -1), feats)
    feats_t, mask_t = _to(device, feats, mask)
    out = model.forward_patches(feats_t, mask_t)
    target = torch.from_numpy(np.repeat(data.scores[idx], 2)).to(device)
    loss = ((out.scores - target) ** 2).mean()
    return out, loss


def _checkpoint(path: Path, model, optimizer, scheduler, stage_index: int, step: int, history: dict) -> None:
    payload = {"model": model.state_dict(), "stage_index": stage_index, "step": step, "history": history,
               "optimizer": optimizer.state_dict() if optimizer else None,
               "scheduler": scheduler.state_dict() if scheduler else None}
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    tmp.replace(path)


def _plain(cfg: TrainConfig) -> dict:
    d = dataclasses.asdict(cfg)
    d["model"] = cfg.model.to_dict()
    d["graph"] = cfg.graph.to_dict()
    return d
