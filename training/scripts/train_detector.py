"""Fine-tune a scan network's detector (keypoint branch and score head) on its own scan pairs, descriptors frozen.

Starts from ``--init`` (default: the bundled ``graphite-scans``), rebuilds the scan set it was
trained on from its metadata (a cache hit when ``--cache-dir`` holds it), and runs
:class:`graphite_train.scenes.score_stage.ScanScoreStage`. The output's descriptors equal the
input's bit for bit; the script checks it on a batch of the set before writing. Example (from the
repository root)::

    OMP_NUM_THREADS=1 python training/scripts/train_detector.py --steps 1500 -o runs/scan-detector.pt
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from graphite_features.threads import limit_threads
from graphite_features.weights import load_weights, save_weights
from graphite_train import TrainConfig
from graphite_train.scenes import ScanDataConfig
from graphite_train.scenes.score_stage import DetectorTrainer, ScanScoreStage


def scan_config_of(metadata: dict) -> ScanDataConfig:
    """The ScanDataConfig a scan network was trained on, from its weights metadata (``scan_data``)."""
    if "scan_data" not in metadata:
        raise SystemExit("--init weights carry no scan_data: they were not trained by the scan stage")
    fields = {k: tuple(v) if isinstance(v, list) else v for k, v in metadata["scan_data"].items()
              if k in ScanDataConfig.__dataclass_fields__}
    return ScanDataConfig(**fields)


def same_descriptors(a, b, stage: ScanScoreStage, count: int = 256) -> bool:
    """Whether networks ``a`` and ``b`` give identical descriptors on ``count`` patches of the set."""
    data = stage.dataset
    feats = torch.from_numpy(data.anchor_feats[:count].astype(np.float32))
    mask = torch.from_numpy(data.anchor_mask[:count])
    with torch.inference_mode():
        da, db = (m.eval().forward_patches(feats, mask, keypoints=False).descriptors for m in (a, b))
    return bool(torch.equal(da, db))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("-o", "--output", required=True)
    p.add_argument("--init", default="graphite-scans", help="a bundled model's name or a weights file (default graphite-scans)")
    p.add_argument("--steps", type=int, default=1500)
    p.add_argument("--batch-size", type=int, default=ScanScoreStage.batch_size)
    p.add_argument("--value-weight", type=float, default=ScanScoreStage.value_weight)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--mesh-dir", default="../shared/data/meshes")
    p.add_argument("--cache-dir", default="runs/cache")
    args = p.parse_args()
    init, metadata = load_weights(args.init)
    data = scan_config_of(metadata)
    cfg = TrainConfig(seed=args.seed, lr=args.lr, model=init.config, graph=init.graph_config)
    stage = ScanScoreStage(steps=args.steps, mesh_dir=Path(args.mesh_dir), data=data, batch_size=args.batch_size,
                           value_weight=args.value_weight)
    t0 = time.perf_counter()
    with limit_threads(1):
        history = DetectorTrainer([stage], cfg, device="cpu", init=init).run(args.output, cache_dir=args.cache_dir)
    tuned, tuned_meta = load_weights(args.output)
    if not same_descriptors(init, tuned, stage):
        raise SystemExit("the fine-tuned network's descriptors differ from --init's: the descriptor path was not frozen")
    summary = {"detector": {"init": str(args.init), "steps": args.steps, "batch_size": args.batch_size,
                            "value_weight": args.value_weight, "lr": args.lr, "seed": args.seed,
                            "seconds": history["seconds"], "wall_s": time.perf_counter() - t0,
                            "final_losses": history["final_running_losses"]},
               "command": "python " + " ".join(sys.argv)}
    keep = {k: v for k, v in metadata.items() if k not in ("model", "inference")}
    if "inference" in metadata:
        keep["inference"] = metadata["inference"]
    save_weights(tuned, args.output, metadata={**keep, **summary, "train": tuned_meta.get("train")})
    Path(args.output).with_suffix(".json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
