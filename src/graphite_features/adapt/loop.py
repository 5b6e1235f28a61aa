"""The adaptation training loop: batches of matched patch pairs, the losses, AdamW with a cosine decay, checkpoints.

The batch of step ``s`` is drawn from ``numpy.random.default_rng([seed, s])``, and a checkpoint
holds the network, the optimiser and the schedule, so a run stopped at any step and resumed ends
with the weights of an uninterrupted one. The checkpoint helpers here are the trainer's too.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..errors import InvalidArgumentError, WeightsError, check_positive, check_positive_int
from ..network import GraphiteNet
from .losses import descriptor_distillation, descriptor_triplet, not_negative_mask, output_distillation
from .pairs import PairSet

#: Gradient-norm clip applied before every optimiser step.
CLIP_NORM = 5.0


def cosine_schedule(optimizer: torch.optim.Optimizer, steps: int) -> torch.optim.lr_scheduler.LambdaLR:
    """Learning rate from 1x down to 0.05x of the base over ``steps`` (half a cosine)."""
    return torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda s: 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(s / max(steps, 1), 1.0))))


def save_checkpoint(path: Path, state: dict, *, format_name: str, version: int) -> None:
    """Write ``state`` (tensors and plain Python values only) atomically, tagged with its format."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save({"format": format_name, "version": version, **state}, tmp)
    tmp.replace(path)


def load_checkpoint(path: Path, device: torch.device | str, *, format_name: str, version: int, what: str = "checkpoint") -> dict:
    """Read a checkpoint written by :func:`save_checkpoint` (``weights_only=True``: no code is unpickled);
    ``what`` names its kind in the error for a file of another format.

    Raises:
        WeightsError: unreadable, of another format, or of another version.
    """
    try:
        state = torch.load(path, map_location=device, weights_only=True)
    except Exception as exc:  # torch raises several types for corrupt or foreign files
        raise WeightsError(f"cannot read checkpoint {path}: {exc}") from None
    if not isinstance(state, dict) or state.get("format") != format_name:
        raise WeightsError(f"{path} is not a {what}")
    if state.get("version") != version:
        raise WeightsError(f"checkpoint {path} has version {state.get('version')}, this version reads {version}")
    return state


@dataclass(frozen=True)
class LoopConfig:
    """The optimiser and the loss of adaptation.

    Attributes:
        batch_size: patch pairs per step, shared equally by the pools that have pairs.
        groups_per_batch: a pool's share of a batch comes from this many groups (scans, or sets of
            scans registered together), so every anchor has negatives it is known not to match.
        lr, weight_decay: AdamW; the rate decays by a cosine to 0.05x over the run.
        margin: the ratio triplet's m.
        exclude_radius: positives within this many patch radii of an anchor are near-positives, not negatives.
        distill_weight: weight of the descriptor distillation toward the starting model (0: off).
        output_weight: weight of the keypoint-value and score distillation, which keeps the outputs
            that the descriptor loss does not train where the starting model had them (0: off).
        output_patches: patches of a batch the keypoint branch runs on for that term.
    """

    batch_size: int = 64
    groups_per_batch: int = 2
    lr: float = 3e-4
    weight_decay: float = 1e-5
    margin: float = 1.0
    exclude_radius: float = 1.5
    distill_weight: float = 0.0
    output_weight: float = 1.0
    output_patches: int = 32

    def __post_init__(self) -> None:
        check_positive_int("LoopConfig.batch_size", self.batch_size, minimum=2)
        check_positive_int("LoopConfig.groups_per_batch", self.groups_per_batch)
        check_positive_int("LoopConfig.output_patches", self.output_patches)
        check_positive("LoopConfig.lr", self.lr)
        check_positive("LoopConfig.margin", self.margin)
        for name in ("weight_decay", "exclude_radius", "distill_weight", "output_weight"):
            if not getattr(self, name) >= 0:
                raise InvalidArgumentError(f"LoopConfig.{name} must be >= 0, got {getattr(self, name)}")


def draw_batch(pools: Sequence[PairSet], batch_size: int, groups_per_batch: int, rng: np.random.Generator) -> PairSet:
    """A batch from the non-empty ``pools``, an equal share each.

    A pool's share comes from ``groups_per_batch`` of its groups drawn with probabilities in
    proportion to their sizes (without replacement), split equally between them, each group's
    pairs drawn without replacement (all of them when it has fewer).
    """
    pools = [p for p in pools if len(p)]
    if not pools:
        raise InvalidArgumentError("no training pairs: every pool is empty")
    share = [batch_size // len(pools) + (k < batch_size % len(pools)) for k in range(len(pools))]
    parts = []
    for pool, want in zip(pools, share):
        groups, sizes = np.unique(pool.group, return_counts=True)
        chosen = rng.choice(groups, size=min(groups_per_batch, len(groups)), replace=False, p=sizes / sizes.sum())
        for g_i, g in enumerate(chosen):
            rows = np.flatnonzero(pool.group == g)
            n = want // len(chosen) + (g_i < want % len(chosen))
            parts.append(pool.take(np.sort(rng.choice(rows, size=min(n, len(rows)), replace=False))))
    width = pools[0].anchor_mask.shape[1]
    return PairSet.concat(parts, width)


def _trimmed(mask: np.ndarray, feats: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    """Padded patches cut to the widest valid patch, as tensors."""
    width = max(int(mask.sum(axis=1).max()), 1)
    return torch.from_numpy(np.ascontiguousarray(feats[:, :width])), torch.from_numpy(np.ascontiguousarray(mask[:, :width]))


def batch_loss(model: GraphiteNet, teacher: GraphiteNet | None, batch: PairSet, config: LoopConfig, *,
               other_groups: bool = False) -> tuple[torch.Tensor, dict[str, float]]:
    """The loss of one batch: L_D (+ distill_weight x descriptor distillation) (+ output_weight x value/score distillation).

    ``teacher`` is the frozen starting model (needed when either distillation is on);
    ``other_groups``: whether pairs of two groups may be each other's negatives (see
    :func:`~graphite_features.adapt.losses.not_negative_mask`).
    """
    b = len(batch)
    width = batch.anchor_mask.shape[1]
    mask = np.concatenate([batch.anchor_mask, batch.pos_mask])
    feats, mask_t = _trimmed(mask, np.concatenate([batch.anchor_feats, batch.pos_feats]).reshape(2 * b, width, -1))
    out = model.forward_patches(feats, mask_t, keypoints=False)
    not_neg = torch.from_numpy(not_negative_mask(batch.group, batch.world, batch.radius, config.exclude_radius,
                                                 other_groups=other_groups))
    loss = descriptor_triplet(out.descriptors[:b], out.descriptors[b:], not_neg, config.margin)
    parts = {"L_D": float(loss.item())}
    if teacher is not None and (config.distill_weight > 0 or config.output_weight > 0):
        with torch.no_grad():
            taught = teacher.forward_patches(feats, mask_t, keypoints=False) if config.distill_weight > 0 else None
        if config.distill_weight > 0:
            distill = descriptor_distillation(out.descriptors, taught.descriptors)
            loss = loss + config.distill_weight * distill
            parts["distill"] = float(distill.item())
        if config.output_weight > 0:
            k = min(config.output_patches, 2 * b)
            sub_f, sub_m = feats[:k], mask_t[:k]
            mine = model.forward_patches(sub_f, sub_m, keypoints=True)
            with torch.no_grad():
                theirs = teacher.forward_patches(sub_f, sub_m, keypoints=True)
            guard = output_distillation(mine.values, theirs.values, sub_m, mine.scores, theirs.scores)
            loss = loss + config.output_weight * guard
            parts["outputs"] = float(guard.item())
    return loss, parts


@dataclass
class Optimiser:
    """AdamW and its cosine schedule over ``steps`` steps, on ``model``'s parameters."""

    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LambdaLR

    @classmethod
    def create(cls, model: GraphiteNet, config: LoopConfig, steps: int, state: dict | None = None) -> Optimiser:
        """A fresh one, or one restored from ``state`` (from :meth:`state`)."""
        optimizer = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
        scheduler = cosine_schedule(optimizer, steps)
        if state is not None:
            optimizer.load_state_dict(state["optimizer"])
            scheduler.load_state_dict(state["scheduler"])
        return cls(optimizer, scheduler)

    def state(self) -> dict:
        return {"optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict()}


def run_steps(model: GraphiteNet, teacher: GraphiteNet | None, pools: Sequence[PairSet], optimiser: Optimiser, *,
              config: LoopConfig, seed: int, start: int, stop: int, other_groups: bool = False,
              running: dict[str, float] | None = None, on_step: Callable[[int, dict[str, float]], None] | None = None) -> dict[str, float]:
    """Optimiser steps ``start`` ... ``stop - 1`` on batches from ``pools``.

    Args:
        model: trained in place (put in train mode, left in eval mode); teacher: the frozen start.
        optimiser: its schedule is at step ``start``.
        config: the loop's settings; seed: the run's seed (step s draws from ``default_rng([seed, s])``).
        other_groups: see :func:`batch_loss`.
        running: running means of the loss parts so far (updated and returned).
        on_step: called after each step as ``on_step(step_done, running)`` (progress, checkpoints);
            a KeyboardInterrupt raised inside a step propagates after the model is back in eval mode.

    Returns:
        The running means of the loss parts.
    """
    running = dict(running or {})
    model.train()
    try:
        for step in range(start, stop):
            batch = draw_batch(pools, config.batch_size, config.groups_per_batch, np.random.default_rng([seed, step]))
            loss, parts = batch_loss(model, teacher, batch, config, other_groups=other_groups)
            optimiser.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), CLIP_NORM)
            optimiser.optimizer.step()
            optimiser.scheduler.step()
            for k, v in parts.items():
                running[k] = v if k not in running else 0.95 * running[k] + 0.05 * v
            if on_step is not None:
                on_step(step + 1, running)
    finally:
        model.eval()
    return running


def seconds_per_step(model: GraphiteNet, teacher: GraphiteNet | None, pools: Sequence[PairSet], config: LoopConfig, *,
                     seed: int, trials: int = 3) -> float:
    """Median seconds of a step (forward, backward, no update) on batches like the run's; the model is unchanged."""
    import time

    times = []
    model.train()
    try:
        for k in range(trials):
            batch = draw_batch(pools, config.batch_size, config.groups_per_batch, np.random.default_rng([seed, 1 << 31, k]))
            t0 = time.perf_counter()
            loss, _ = batch_loss(model, teacher, batch, config)
            loss.backward()
            times.append(time.perf_counter() - t0)
    finally:
        model.zero_grad(set_to_none=True)
        model.eval()
    return float(np.median(times)) * 1.1  # the optimiser step and the bookkeeping
