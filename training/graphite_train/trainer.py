"""A stage-by-stage training loop with checkpoints and exact resume.

A :class:`Stage` carries its own data and loss; :class:`Trainer` runs a list of them in order on
one :class:`~graphite_features.network.GraphiteNet`, each with a fresh AdamW optimiser and a cosine
learning-rate decay over its steps. The batch of step ``s`` of stage ``i`` is drawn from
``numpy.random.default_rng([seed, i, s])``, so a run stopped and resumed from any checkpoint ends
with the same weights as an uninterrupted one.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np
import torch
from tqdm.auto import tqdm

from graphite_features.adapt.loop import CLIP_NORM, cosine_schedule
from graphite_features.adapt.loop import load_checkpoint as sdk_load_checkpoint
from graphite_features.adapt.loop import save_checkpoint as sdk_save_checkpoint
from graphite_features.device import resolve_device
from graphite_features.errors import InvalidArgumentError
from graphite_features.network import GraphiteNet
from graphite_features.weights import save_weights

from .config import TrainConfig

CHECKPOINT_FORMAT = "graphite-train-checkpoint"
CHECKPOINT_VERSION = 1
#: Loss curves keep one point every this many steps.
CURVE_EVERY = 10


@runtime_checkable
class Stage(Protocol):
    """One training stage: its data and its loss.

    Attributes:
        name: unique within a run; keys the loss curves and timings in the history.
        steps: optimiser steps of this stage.

    A stage may also expose ``metadata: dict`` (plain Python values, filled by ``prepare``); the
    trainer merges it into the weights file's metadata.
    """

    name: str
    steps: int

    def prepare(self, seed: int, cache_dir: Path, progress: bool) -> None:
        """Build or load the stage's data (deterministic from ``seed``); called before its first step."""
        ...

    def loss(self, model: GraphiteNet, rng: np.random.Generator, device: torch.device) -> tuple[torch.Tensor, dict[str, float]]:
        """Draw a batch with ``rng`` and return (scalar loss to minimise, named parts for logging)."""
        ...


def checkpoint_path(output: str | Path) -> Path:
    """The checkpoint written beside a weights file: ``output`` + ".ckpt"."""
    output = Path(output)
    return output.with_name(output.name + ".ckpt")


def save_checkpoint(path: Path, state: dict) -> None:
    """Write ``state`` (tensors and plain Python values only) atomically, as a training checkpoint."""
    sdk_save_checkpoint(path, state, format_name=CHECKPOINT_FORMAT, version=CHECKPOINT_VERSION)


def load_checkpoint(path: Path, device: torch.device) -> dict:
    """Read a checkpoint written by :func:`save_checkpoint` (``weights_only=True``: no code is unpickled)."""
    return sdk_load_checkpoint(path, device, format_name=CHECKPOINT_FORMAT, version=CHECKPOINT_VERSION,
                               what="graphite training checkpoint")


class Trainer:
    """Runs ``stages`` in order on a fresh GraphiteNet and writes a weights file.

    Args:
        stages: the stages, run in this order (names must be unique).
        config: the run's TrainConfig (seed, optimiser, checkpoint interval, model and graph).
        device: "auto" (a GPU when present), "cpu", "cuda" or "cuda:N".
        progress: show tqdm bars with the running losses.
    """

    def __init__(self, stages: Sequence[Stage], config: TrainConfig, *, device: str | torch.device = "auto",
                 progress: bool = True) -> None:
        names = [s.name for s in stages]
        if len(set(names)) != len(names):
            raise InvalidArgumentError(f"stage names must be unique, got {names}")
        self.stages = list(stages)
        self.config = config
        self.device = resolve_device(device)
        self.progress = progress

    def new_model(self) -> GraphiteNet:
        """The network at its seeded initialisation, on the trainer's device."""
        torch.manual_seed(self.config.seed)
        return GraphiteNet(self.config.model, self.config.graph).to(self.device)

    def run(self, output: str | Path, *, cache_dir: str | Path, resume: bool = False,
            stop_after: int | None = None) -> dict:
        """Train and write the weights file ``output``; its checkpoint is ``checkpoint_path(output)``.

        Args:
            output: weights file to write.
            cache_dir: handed to every stage's ``prepare``.
            resume: continue from the checkpoint when one exists (else start afresh).
            stop_after: stop after this many optimiser steps in this call, leaving a checkpoint and
                no weights file.

        Returns:
            The history: "config", "curves" (per stage, every 10 steps), "seconds" (data and per
            stage), "metadata" (merged from the stages), "final_running_losses".
        """
        output = Path(output)
        ckpt_path = checkpoint_path(output)
        model = self.new_model()
        state = load_checkpoint(ckpt_path, self.device) if resume and ckpt_path.is_file() else None
        if state is None:
            history = {"config": self.config.to_dict(), "curves": {}, "seconds": {}, "metadata": {},
                       "final_running_losses": {}}
            stage_index, step = 0, 0
        else:
            self._check_matches(state, ckpt_path)
            model.load_state_dict(state["model"])
            history, stage_index, step = state["history"], state["stage_index"], state["step"]

        t0 = time.perf_counter()
        for stage in self.stages[stage_index:]:
            stage.prepare(self.config.seed, Path(cache_dir), self.progress)
            history["metadata"].update(getattr(stage, "metadata", {}))
        history["seconds"]["data"] = time.perf_counter() - t0

        budget = math.inf if stop_after is None else stop_after
        for si in range(stage_index, len(self.stages)):
            resumed = state if (state is not None and si == stage_index and step > 0) else None
            budget = self._run_stage(si, model, history, ckpt_path, resumed, budget)
            if budget < 0:
                return history
            save_checkpoint(ckpt_path, self._state(model, history, si + 1, 0, None, None, {}))

        model.eval().cpu()
        save_weights(model, output, metadata={"train": history["config"], "seconds": history["seconds"],
                                              "final_losses": history["final_running_losses"],
                                              **history["metadata"]})
        ckpt_path.unlink(missing_ok=True)
        return history

    def _run_stage(self, si: int, model: GraphiteNet, history: dict, ckpt_path: Path, resumed: dict | None,
                   budget: float) -> float:
        """Run stage ``si`` from its start or from ``resumed``; returns the step budget left (-1: stopped)."""
        stage, cfg = self.stages[si], self.config
        optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        scheduler = cosine_schedule(optimizer, stage.steps)
        start, running = 0, {}
        if resumed is not None:
            optimizer.load_state_dict(resumed["optimizer"])
            scheduler.load_state_dict(resumed["scheduler"])
            start, running = resumed["step"], dict(resumed["running"])
        curve = history["curves"].setdefault(stage.name, [])
        t0 = time.perf_counter()
        bar = tqdm(range(start, stage.steps), desc=f"stage {stage.name}", disable=not self.progress, initial=start,
                   total=stage.steps)
        model.train()
        for step in bar:
            if budget <= 0:
                bar.close()
                history["seconds"][stage.name] = history["seconds"].get(stage.name, 0.0) + time.perf_counter() - t0
                opt = (optimizer, scheduler) if step > 0 else (None, None)
                save_checkpoint(ckpt_path, self._state(model, history, si, step, *opt, running))
                return -1
            budget -= 1
            loss, parts = stage.loss(model, np.random.default_rng([cfg.seed, si, step]), self.device)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), CLIP_NORM)
            optimizer.step()
            scheduler.step()
            for k, v in parts.items():
                running[k] = v if k not in running else 0.95 * running[k] + 0.05 * v
            if step % CURVE_EVERY == 0:
                curve.append({"step": step, "loss": float(loss.item()), **parts})
                bar.set_postfix({k: f"{v:.3f}" for k, v in running.items()})
            if (step + 1) % cfg.checkpoint_every == 0 and step + 1 < stage.steps:
                history["seconds"][stage.name] = history["seconds"].get(stage.name, 0.0) + time.perf_counter() - t0
                t0 = time.perf_counter()
                save_checkpoint(ckpt_path, self._state(model, history, si, step + 1, optimizer, scheduler, running))
        history["seconds"][stage.name] = history["seconds"].get(stage.name, 0.0) + time.perf_counter() - t0
        history["final_running_losses"] = dict(running)
        return budget

    def _state(self, model: GraphiteNet, history: dict, stage_index: int, step: int,
               optimizer: torch.optim.Optimizer | None, scheduler: torch.optim.lr_scheduler.LRScheduler | None,
               running: dict[str, float]) -> dict:
        """Everything a checkpoint holds: resume continues at ``step`` of stage ``stage_index``."""
        return {"stages": [s.name for s in self.stages], "stage_index": stage_index, "step": step,
                "model": model.state_dict(), "history": history, "running": dict(running),
                "optimizer": optimizer.state_dict() if optimizer is not None else None,
                "scheduler": scheduler.state_dict() if scheduler is not None else None}

    def _check_matches(self, state: dict, path: Path) -> None:
        names = [s.name for s in self.stages]
        if state["stages"] != names or state["history"]["config"] != self.config.to_dict():
            raise InvalidArgumentError(f"checkpoint {path} was written by a run with other settings "
                                       f"(stages {state['stages']}); rerun with the same options or delete it")
