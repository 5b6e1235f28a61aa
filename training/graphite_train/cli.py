"""``graphite train``: the trainer's command line, reached through the SDK's ``graphite`` command.

    graphite train --recipe graphite-scans -o graphite-scans.pt --card docs/models/graphite-scans.md
    graphite train package WEIGHTS --recipe graphite-scans --card CARD.md -o OUT.pt
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from graphite_features.errors import InvalidArgumentError

from .recipes import RECIPES

#: TrainConfig fields ``graphite train`` can change, as options (``--stage1-steps`` ...).
OVERRIDES = ("stage", "stage1_steps", "stage2_steps", "stage1_corners", "stage2_pairs", "batch_size")


def build_parser(prog: str = "graphite train") -> argparse.ArgumentParser:
    """Options of ``graphite train`` (exposed for tests and docs)."""
    p = argparse.ArgumentParser(
        prog=prog, description="train a bundled model's recipe and write its weights file, packaged with its settings "
                               f"(and card, with --card); '{prog} package --help' re-packages a trained file")
    p.add_argument("-o", "--output", required=True, help="weights file to write (.pt); its checkpoint goes beside it")
    p.add_argument("--recipe", choices=tuple(RECIPES), default=next(iter(RECIPES)),
                   help=f"the model to train (default {next(iter(RECIPES))})")
    p.add_argument("--mesh-dir", required=True, help="the shared meshes (in this repository: ../shared/data/meshes); the "
                                                     "committed held-out split is never trained on")
    p.add_argument("--card", default=None, help="the model card (Markdown with front matter) to package with the weights")
    p.add_argument("--cache-dir", default=None, help="generated training data cache (default: beside the output)")
    p.add_argument("--seed", type=int, default=None, help="the run's one seed (default: the recipe's, 0)")
    p.add_argument("--quick", action="store_true", help="a few dozen steps on small data (smoke test)")
    p.add_argument("--resume", action="store_true", help="continue from the checkpoint beside the output")
    p.add_argument("--device", default="cpu", help="cpu (default), cuda or auto")
    stage = p.add_argument_group("graphite-objects only: change its TrainConfig")
    stage.add_argument("--stage", choices=("1", "2", "both"), default=None)
    for name in OVERRIDES[1:]:
        stage.add_argument(f"--{name.replace('_', '-')}", type=int, default=None)
    p.add_argument("-q", "--quiet", action="store_true")
    return p


def build_package_parser(prog: str = "graphite train package") -> argparse.ArgumentParser:
    """Options of ``graphite train package``."""
    p = argparse.ArgumentParser(prog=prog, description="write a trained weights file again with a recipe's settings and a "
                                                       "model card; the network is unchanged")
    p.add_argument("weights", help="the trained weights file")
    p.add_argument("-o", "--output", required=True)
    p.add_argument("--recipe", choices=tuple(RECIPES), required=True)
    p.add_argument("--card", required=True, help="the model card (Markdown with front matter)")
    p.add_argument("--mesh-dir", required=True, help="the shared meshes (the objects recipe calibrates its radius on them)")
    return p


def _read_card(path: str | None) -> str | None:
    if path is None:
        return None
    if not Path(path).is_file():
        raise InvalidArgumentError(f"--card {path!r} does not exist")
    return Path(path).read_text(encoding="utf-8")


def main(argv: list[str] | None = None, prog: str = "graphite train") -> int:
    """Parse ``argv`` and train (or package); returns the exit status (errors propagate to the caller's handler)."""
    from .recipes import recipe, repackage, run_recipe

    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["package"]:
        args = build_package_parser(f"{prog} package").parse_args(argv[1:])
        out = repackage(args.weights, args.output, recipe_name=args.recipe, card=_read_card(args.card), mesh_dir=args.mesh_dir)
        print(f"wrote {out}")
        return 0
    args = build_parser(prog).parse_args(argv)
    changes = {name: getattr(args, name) for name in OVERRIDES if getattr(args, name) is not None}
    if changes and args.recipe != "graphite-objects":
        raise InvalidArgumentError(f"--{next(iter(changes)).replace('_', '-')} changes the graphite-objects recipe only")
    rec = recipe(args.recipe, seed=args.seed, quick=args.quick, **changes)
    history = run_recipe(rec, args.output, mesh_dir=args.mesh_dir, cache_dir=args.cache_dir, card=_read_card(args.card),
                         quick=args.quick, device=args.device, resume=args.resume, progress=not args.quiet,
                         command=" ".join(["graphite", "train", *map(shlex.quote, argv)]))
    if not args.quiet:
        print(f"wrote {args.output}  ({', '.join(f'{k} {v:.0f} s' for k, v in history['seconds'].items())})")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
