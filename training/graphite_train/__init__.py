"""graphite_train: the training code behind graphite_features' bundled weights.

``Trainer`` runs a list of ``Stage`` objects (each with its own data and loss: ``CornerStage``,
``PosePairStage``) with checkpoints and exact resume; ``train`` builds them from a ``TrainConfig``.
Depends on the SDK (``graphite_features``) only; the SDK never imports it. It owns the shared meshes'
committed train / held-out split (``graphite_train.meshes``), which the benchmark harness reads to
evaluate on the held-out meshes. Install from a checkout: ``pip install -e ./training``.
"""

from .config import TrainConfig
from .loop import build_stages, train
from .stage1 import CornerStage
from .stage2 import PosePairStage
from .trainer import Stage, Trainer

__all__ = ["CornerStage", "PosePairStage", "Stage", "TrainConfig", "Trainer", "build_stages", "train"]
