"""The configuration of a training run (saved in the weights file's metadata)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from graphite_features.errors import InvalidArgumentError
from graphite_features.network import GraphConfig, ModelConfig

#: ``TrainConfig.stage`` values and the stages they run, in order.
STAGE_CHOICES: dict[str, tuple[str, ...]] = {"1": ("1",), "2": ("2",), "both": ("1", "2")}


@dataclass(frozen=True)
class TrainConfig:
    """Everything that determines a training run.

    Attributes:
        stage: "1" (synthetic corners), "2" (pose pairs on meshes) or "both".
        stage1_corners / stage1_steps: corner pairs generated and optimiser steps of stage 1.
        stage2_pairs / stage2_steps / stage2_seeds: pose pairs, steps and matched patches per pair.
        num_procedural: procedural shapes added to the training meshes in stage 2.
        held_out_fraction: share of the mesh folder kept out of training; the split itself is the committed
            manifest ``graphite_train/mesh_split.json`` (graphite_train.meshes.read_mesh_split), whose share is 0.25:
            another value is refused.
        batch_size: patch pairs per step. lr / weight_decay: AdamW, cosine decay per stage.
        stage2_score_replay: weight of the stage-1 score loss replayed during stage 2 (the score
            has no stage-2 target; replay keeps it calibrated).
        margin: triplet margin m. seed: the single seed of data, initialisation and batches.
        patch_size: n. checkpoint_every: steps between checkpoints.
        model: the network's architecture. graph: the patch-graph rule used for the stage-1 labels
            and by the network (saved in the weights file).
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

    def __post_init__(self) -> None:
        if self.stage not in STAGE_CHOICES:
            raise InvalidArgumentError(f"TrainConfig.stage must be '1', '2' or 'both', got {self.stage!r}")
        for name in ("stage1_corners", "stage2_pairs", "stage2_seeds", "batch_size", "patch_size", "checkpoint_every"):
            if getattr(self, name) < 1:
                raise InvalidArgumentError(f"TrainConfig.{name} must be at least 1, got {getattr(self, name)}")
        for name in ("stage1_steps", "stage2_steps", "num_procedural"):
            if getattr(self, name) < 0:
                raise InvalidArgumentError(f"TrainConfig.{name} must not be negative, got {getattr(self, name)}")

    @classmethod
    def quick(cls, **changes) -> TrainConfig:
        """A few hundred steps on small data: for tests and smoke runs."""
        base = dict(stage1_corners=96, stage1_steps=150, stage2_pairs=12, stage2_steps=100, num_procedural=4,
                    batch_size=24, checkpoint_every=100, stage2_seeds=12)
        return cls(**{**base, **changes})

    def to_dict(self) -> dict:
        """Plain-Python form (numbers, strings, lists, dicts) for weights metadata and checkpoints."""
        d = dataclasses.asdict(self)
        d["model"] = self.model.to_dict()
        d["graph"] = self.graph.to_dict()
        return d
