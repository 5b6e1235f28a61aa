"""The scan-data training experiments of docs/model_card.md, one named variant per run.

Each variant is a list of stages run by :class:`graphite_train.Trainer`; ``--init`` starts from a
weights file (the bundled one by default for the "mixed" variants) instead of the seeded
initialisation. Example (from the repository root)::

    OMP_NUM_THREADS=1 python training/scripts/train_scan.py --variant mixed -o runs/mixed.pt

Variants:
    scan          fresh network, scan stage only (no score target).
    mixed         bundled weights (corners + pose pairs), then the scan stage with the corner
                  score replayed.
    mixed-hard    as mixed, near-positive exclusion off (hardest negative over all other patches).
    mixed-wide    as mixed, 128 patch pairs per step (more negatives).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

from graphite_features.model import GraphiteNet
from graphite_features.weights import load_weights, save_weights
from graphite_train import CornerStage, TrainConfig, Trainer
from graphite_train.scenes import ScanDataConfig, ScanStage

VARIANTS = {
    "scan": dict(init=False, replay=False),
    "mixed": dict(init=True, replay=True),
    "mixed-hard": dict(init=True, replay=True, exclude_radius=0.0),
    "mixed-wide": dict(init=True, replay=True, batch_size=128),
}


class _FromWeights(Trainer):
    """A Trainer whose network starts from a weights file."""

    def __init__(self, *args, init: Path | None, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.init = init

    def new_model(self) -> GraphiteNet:
        model = super().new_model()
        weights, _ = load_weights(self.init)
        if weights.config != model.config or weights.graph_config != model.graph_config:
            raise SystemExit(f"--init weights have another architecture or graph rule than {self.config}")
        model.load_state_dict(weights.state_dict())
        return model


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--variant", choices=sorted(VARIANTS), required=True)
    p.add_argument("-o", "--output", required=True)
    p.add_argument("--steps", type=int, default=2500)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--mesh-dir", default="../shared/data/meshes")
    p.add_argument("--cache-dir", default="runs/cache")
    p.add_argument("--init", default=None, help="weights to start from (default: the bundled ones, for mixed*)")
    p.add_argument("--replay-corners", type=int, default=2000, help="corner pairs generated for the score replay")
    args = p.parse_args()
    v = dict(VARIANTS[args.variant])
    init, replay = v.pop("init"), v.pop("replay")
    cfg = TrainConfig(seed=args.seed)
    corners = CornerStage(steps=0, num_corners=args.replay_corners, batch_size=cfg.batch_size, graph=cfg.graph)
    stage = ScanStage(steps=args.steps, mesh_dir=Path(args.mesh_dir), data=ScanDataConfig(),
                      replay=corners if replay else None, replay_weight=cfg.stage2_score_replay if replay else 0.0,
                      **{"batch_size": cfg.batch_size, **v})
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    if init:
        trainer = _FromWeights([stage], cfg, device="cpu", init=Path(args.init) if args.init else None)
    else:
        trainer = Trainer([stage], cfg, device="cpu")
    history = trainer.run(args.output, cache_dir=args.cache_dir)
    summary = {"variant": args.variant, "steps": args.steps, "seed": args.seed, "init": args.init or ("bundled" if init else None),
               "seconds": history["seconds"], "wall_s": time.perf_counter() - t0,
               "final_losses": history["final_running_losses"]}
    model, metadata = load_weights(args.output)
    save_weights(model, args.output, metadata={**metadata, "command": "python " + " ".join(sys.argv), **summary})
    Path(args.output).with_suffix(".json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
