"""``train``: the stages a TrainConfig asks for, run by the Trainer (what ``graphite train`` calls)."""

from __future__ import annotations

from pathlib import Path

from graphite_features.errors import InvalidArgumentError

from .config import STAGE_CHOICES, TrainConfig
from .stage1 import CornerStage
from .stage2 import PosePairStage
from .trainer import Stage, Trainer


def build_stages(cfg: TrainConfig, mesh_dir: str | Path | None = None) -> list[Stage]:
    """Stage objects for ``cfg.stage``: "1" corners, "2" pose pairs (replaying the corner score loss), "both"."""
    wanted = STAGE_CHOICES[cfg.stage]
    corners = CornerStage(steps=cfg.stage1_steps, num_corners=cfg.stage1_corners, batch_size=cfg.batch_size,
                          margin=cfg.margin, patch_size=cfg.patch_size, graph=cfg.graph)
    stages: list[Stage] = [corners] if "1" in wanted else []
    if "2" in wanted:
        if mesh_dir is None or not Path(mesh_dir).is_dir():
            raise InvalidArgumentError(f"stage 2 needs a folder of meshes, got mesh_dir={mesh_dir!r}")
        stages.append(PosePairStage(
            steps=cfg.stage2_steps, mesh_dir=Path(mesh_dir), num_pairs=cfg.stage2_pairs, num_seeds=cfg.stage2_seeds,
            num_procedural=cfg.num_procedural, held_out_fraction=cfg.held_out_fraction, batch_size=cfg.batch_size,
            margin=cfg.margin, patch_size=cfg.patch_size, replay=corners, replay_weight=cfg.stage2_score_replay))
    return stages


def train(output: str | Path, config: TrainConfig | None = None, *, mesh_dir: str | Path | None = None,
          cache_dir: str | Path | None = None, device: str = "auto", resume: bool = False, progress: bool = True,
          stop_after: int | None = None) -> dict:
    """Train GraphiteNet (stage 1, stage 2 or both) and write a weights file to ``output``.

    Args:
        output: weights file to write; its checkpoint is ``output`` + ".ckpt".
        config: TrainConfig (default: the full run that made the bundled weights).
        mesh_dir: folder of stage-2 meshes (needed when stage 2 runs); a held-out share is kept out.
        cache_dir: where the stage-1 data set is cached (default: ``cache`` beside ``output``).
        device: "auto" (a GPU when present), "cpu" or "cuda".
        resume: continue from the checkpoint if one exists: mid-stage, between stages or after the last.
        progress: show tqdm progress bars with the running losses.
        stop_after: stop after this many optimiser steps in this call, leaving a checkpoint and no
            weights file (continue with ``resume=True``); the resumed run ends with the same weights
            as an uninterrupted one.

    Returns:
        History dict: per-stage loss curves (every 10 steps), seconds, metadata (held-in mesh names).
    """
    cfg = config or TrainConfig()
    output = Path(output)
    cache = Path(cache_dir) if cache_dir is not None else output.parent / "cache"
    trainer = Trainer(build_stages(cfg, mesh_dir), cfg, device=device, progress=progress)
    return trainer.run(output, cache_dir=cache, resume=resume, stop_after=stop_after)
