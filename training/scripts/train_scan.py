"""The scan-data training experiments of docs/model_card.md, one named variant per run.

Each variant is a list of stages run by :class:`graphite_train.Trainer`; ``--init`` starts from a
weights file (the bundled one by default for the "mixed" variants) instead of the seeded
initialisation. Example (from the repository root)::

    OMP_NUM_THREADS=1 python training/scripts/train_scan.py --variant mixed -o runs/mixed.pt

Variants:
    scan          fresh network, scan stage only (no score target).
    scan-score    fresh network, scan stage with the corner score replayed (``--frame`` picks the LRF).
    mixed         bundled weights (corners + pose pairs), then the scan stage with the corner
                  score replayed.
    mixed-hard    as mixed, near-positive exclusion off (hardest negative over all other patches).
    mixed-wide    as mixed, 128 patch pairs per step (more negatives).
    distill       as mixed, plus L_KD: the student's descriptors pulled towards a teacher's
                  (``--teacher``, default the bundled graphite-scans) on ``--teacher-patch-size``-member
                  patches around the same seeds, e.g. a 128-member student of the 225-member network.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from graphite_features.config import FRAMES, SAMPLINGS, GraphConfig, ModelConfig
from graphite_features.errors import InvalidArgumentError
from graphite_features.model import GraphiteNet
from graphite_features.threads import limit_threads
from graphite_features.weights import load_weights, save_weights
from graphite_train import CornerStage, TrainConfig, Trainer
from graphite_train.scenes import DistillStage, ScanDataConfig, ScanStage
from graphite_train.scenes.options import add_generator_options, generator_config

VARIANTS = {
    "scan": dict(init=False, replay=False),
    "scan-score": dict(init=False, replay=True),
    "mixed": dict(init=True, replay=True),
    "mixed-hard": dict(init=True, replay=True, exclude_radius=0.0),
    "mixed-wide": dict(init=True, replay=True, batch_size=128),
    "distill": dict(init=True, replay=True, distill=True),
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
    p.add_argument("--init", default=None, help="mixed*: weights to start from (default: the bundled ones); refused by the fresh variants")
    p.add_argument("--frame", choices=FRAMES, default="shot", help="LRF rule of the network (mixed*: must be the --init weights')")
    p.add_argument("--sampling", choices=SAMPLINGS, default="nearest", help="patch-member rule of the network (mixed*: must be the --init weights')")
    p.add_argument("--radius", type=float, nargs=2, default=ScanDataConfig.radius, metavar=("MIN", "MAX"),
                   help="patch radius range of the scan pairs, metres (default 0.15 0.30)")
    p.add_argument("--replay-corners", type=int, default=2000, help="corner pairs generated for the score replay")
    p.add_argument("--corner-steps", type=int, default=0,
                   help="fresh variants: train this many steps on the corners first (stage 1: values, score, descriptors)")
    p.add_argument("--batch-size", type=int, default=None, help="patch pairs per scan step (default: the variant's, 64)")
    p.add_argument("--exclude-radius", type=float, default=None,
                   help="near-positive exclusion in patch radii (default: the variant's, 1.5; 0: hardest over all other patches)")
    p.add_argument("--patch-size", type=int, default=ScanDataConfig.patch_size,
                   help=f"members per patch n of the scan pairs (default {ScanDataConfig.patch_size})")
    p.add_argument("--lr", type=float, default=TrainConfig.lr,
                   help=f"AdamW's peak learning rate, cosine-decayed over the steps (default {TrainConfig.lr:g}; lower to fine-tune an --init)")
    p.add_argument("--teacher", default=None, help="distill: the teacher's weights file or bundled name (default graphite-scans)")
    p.add_argument("--teacher-patch-size", type=int, default=None,
                   help="distill: members per patch the teacher describes (default 225, the shipped scan network's)")
    p.add_argument("--distill-weight", type=float, default=None, help="distill: weight of L_KD (default 1)")
    p.add_argument("--width", type=int, default=1, help="multiply every hidden width of the paper's network by this")
    p.add_argument("--frame-jitter", type=float, default=0.0, metavar="DEG",
                   help="turn every training patch's frame about z by a random angle of this standard deviation (degrees)")
    p.add_argument("--flat-thickness", type=float, default=0.0, metavar="T",
                   help="pairs with a patch thinner than T patch radii are no L_D anchors, only negatives (0: off)")
    add_generator_options(p)
    args = p.parse_args()
    v = dict(VARIANTS[args.variant])
    init, replay, distill = v.pop("init"), v.pop("replay"), v.pop("distill", False)
    if args.init and not init:
        p.error(f"--init is read by the mixed variants only; --variant {args.variant} starts from a fresh network")
    distill_options = {"--teacher": args.teacher, "--teacher-patch-size": args.teacher_patch_size,
                       "--distill-weight": args.distill_weight}
    if not distill and any(value is not None for value in distill_options.values()):
        given = [name for name, value in distill_options.items() if value is not None]
        p.error(f"{', '.join(given)}: read by --variant distill only")
    if distill:
        v.update(teacher=args.teacher or "graphite-scans",
                 teacher_patch_size=DistillStage.teacher_patch_size if args.teacher_patch_size is None else args.teacher_patch_size,
                 distill_weight=DistillStage.distill_weight if args.distill_weight is None else args.distill_weight)
    if not args.lr > 0:
        p.error(f"--lr must be positive, got {args.lr:g}")
    if args.batch_size is not None:
        v["batch_size"] = args.batch_size
    if args.exclude_radius is not None:
        v["exclude_radius"] = args.exclude_radius
    base = ModelConfig()
    model = ModelConfig(trunk=tuple((w * args.width, k) for w, k in base.trunk),
                        keypoint=tuple((w * args.width if i < len(base.keypoint) - 1 else w, k) for i, (w, k) in enumerate(base.keypoint)),
                        descriptor_hidden=base.descriptor_hidden * args.width)
    cfg = TrainConfig(seed=args.seed, lr=args.lr, graph=GraphConfig(frame=args.frame, sampling=args.sampling), model=model)
    corners = CornerStage(steps=0 if init else args.corner_steps, num_corners=args.replay_corners, batch_size=cfg.batch_size,
                          graph=cfg.graph)
    data = generator_config(p, args, frame=args.frame, sampling=args.sampling, radius=tuple(args.radius),
                            patch_size=args.patch_size)
    try:
        stage = (DistillStage if distill else ScanStage)(
            steps=args.steps, mesh_dir=Path(args.mesh_dir), data=data, replay=corners if replay else None,
            replay_weight=cfg.stage2_score_replay if replay else 0.0, frame_jitter_deg=args.frame_jitter,
            flat_thickness=args.flat_thickness, **{"batch_size": cfg.batch_size, **v})
    except InvalidArgumentError as error:
        p.error(str(error))
    stages = [corners, stage] if corners.steps > 0 else [stage]
    t0 = time.perf_counter()
    with limit_threads(1):
        if init:
            trainer = _FromWeights(stages, cfg, device="cpu", init=Path(args.init) if args.init else None)
        else:
            trainer = Trainer(stages, cfg, device="cpu")
        history = trainer.run(args.output, cache_dir=args.cache_dir)
    summary = {"variant": args.variant, "frame": args.frame, "sampling": args.sampling, "radius": list(args.radius),
               "steps": args.steps, "corner_steps": corners.steps,
               "batch_size": stage.batch_size, "exclude_radius": stage.exclude_radius, "scenes": args.scenes, "width": args.width,
               "patch_size": args.patch_size,
               "frames": args.frames, "drift": list(args.drift), "furniture": list(args.furniture), "clutter": list(args.clutter),
               "resolution": list(args.resolution), "depth_bias": list(args.depth_bias), "room_kinds": list(args.room_kinds),
               "lr": args.lr, "frame_jitter_deg": args.frame_jitter, "flat_thickness": args.flat_thickness, "seed": args.seed,
               "init": args.init or ("bundled" if init else None),
               **({"teacher": v["teacher"], "teacher_patch_size": v["teacher_patch_size"], "distill_weight": v["distill_weight"]}
                  if distill else {}),
               "seconds": history["seconds"], "wall_s": time.perf_counter() - t0,
               "final_losses": history["final_running_losses"]}
    model, metadata = load_weights(args.output)
    save_weights(model, args.output, metadata={**metadata, "command": "python " + " ".join(sys.argv), **summary})
    Path(args.output).with_suffix(".json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
