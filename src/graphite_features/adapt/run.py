"""The entry point: :func:`adapt` runs the stages in order, under a time budget, with checkpoints.

1. Read and prepare the scans; hold some out (:func:`~graphite_features.adapt.check.holdout_split`).
2. A registration pass of the starting model over every scan (the check's "before", and the
   first pseudo-poses).
3. Rounds of training on the signals asked for: patch pairs between views of each training scan
   (``"views"``), patch pairs across the confirmed registrations between training scans
   (``"poses"``), the distance to the starting model's descriptors (``"distill"``). With poses
   there are ``rounds`` rounds, and a pass of the improved model over the training scans between
   two rounds gives the next round's poses.
4. A pass of the adapted model over every scan, the label-free check, and the weights file: the
   adapted network when the check says it improved (or ``keep_adapted``), else the starting one.

Every stage's result goes into a checkpoint beside the output (``OUTPUT.ckpt``), written after
each pass, every :data:`CHECKPOINT_EVERY` steps and on Ctrl-C; ``resume=True`` continues from it
and ends with the weights an uninterrupted run writes.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import math
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..errors import InvalidArgumentError, check_positive, check_positive_int
from ..extractor import GraphiteExtractor
from ..network import GraphiteNet
from ..threads import limit_threads, resolve_num_threads
from ..weights import load_weights, package_weights, settings_from_metadata, state_dict_checksum
from .card import adapted_card
from .check import CheckFigures, figures, holdout_split, improved, reference_poses
from .loop import LoopConfig, Optimiser, load_checkpoint, run_steps, save_checkpoint, seconds_per_step
from .pairs import PairSet
from .pseudo import Described, PoseConfig, PoseGraph, pose_pairs, registration_pass
from .scans import ScanSet, load_scans
from .views import ViewConfig, view_pairs

#: The training signals (see the module docstring).
SIGNALS = ("views", "poses", "distill")
#: What ``graphite adapt`` trains on unless told otherwise.
DEFAULT_SIGNALS = ("views", "poses", "distill")
CHECKPOINT_FORMAT = "graphite-adapt-checkpoint"
#: The format of a registration pass kept by ``pass_cache``.
PASS_FORMAT = "graphite-adapt-pass"
CHECKPOINT_VERSION = 1
#: Steps between two checkpoints while training.
CHECKPOINT_EVERY = 50


@dataclass(frozen=True)
class AdaptConfig:
    """What :func:`adapt` does; every field has a default that ``graphite adapt`` uses.

    Attributes:
        signals: a subset of :data:`SIGNALS`, at least one of ``"views"`` and ``"poses"``.
        steps: optimiser steps to train, over all rounds.
        minutes: the wall-clock budget of the whole run: when ``steps`` would not fit in it after
            the registration passes (timed on this machine as the run goes), fewer are trained, at
            least ``min_steps``. A run repeats exactly with the same ``steps`` when the budget holds them.
        holdout: share of the scans held out for the check (never trained on).
        rounds: training rounds with pseudo-poses (a pass of the improved model between two); 1 without.
        view_pairs: views drawn per training scan and round; view_patches: patch pairs per view pair.
        pose_patches: patch pairs per confirmed registration and round.
        loop, views, poses: the training loop's, the views' and the registration passes' settings
            (``loop.distill_weight`` applies when ``"distill"`` is a signal).
        distill_weight: the descriptor distillation's weight with the ``"distill"`` signal.
    """

    signals: tuple[str, ...] = DEFAULT_SIGNALS
    steps: int = 1200
    minutes: float = 15.0
    min_steps: int = 20
    holdout: float = 0.2
    rounds: int = 2
    view_pairs: int = 1
    view_patches: int = 96
    pose_patches: int = 64
    distill_weight: float = 1.0
    loop: LoopConfig = field(default_factory=LoopConfig)
    views: ViewConfig = field(default_factory=ViewConfig)
    poses: PoseConfig = field(default_factory=PoseConfig)

    def __post_init__(self) -> None:
        signals = tuple(self.signals)
        unknown = set(signals) - set(SIGNALS)
        if unknown or not {"views", "poses"} & set(signals):
            raise InvalidArgumentError(f"signals must be some of {SIGNALS}, with views or poses among them, got {list(signals)}")
        object.__setattr__(self, "signals", tuple(s for s in SIGNALS if s in signals))
        check_positive("minutes", self.minutes)
        check_positive_int("steps", self.steps)
        check_positive_int("min_steps", self.min_steps)
        for name in ("rounds", "view_pairs", "view_patches", "pose_patches"):
            check_positive_int(name, getattr(self, name))
        if not self.distill_weight >= 0:
            raise InvalidArgumentError(f"distill_weight must be >= 0, got {self.distill_weight}")

    @property
    def training_rounds(self) -> int:
        """Rounds actually run: ``rounds`` with pseudo-poses, else 1."""
        return self.rounds if "poses" in self.signals else 1

    @property
    def loop_config(self) -> LoopConfig:
        """The loop's settings with the distillation weight the signals give."""
        weight = self.distill_weight if "distill" in self.signals else 0.0
        return dataclasses.replace(self.loop, distill_weight=weight)

    def with_changes(self, **changes) -> AdaptConfig:
        """A copy with fields changed by name (unknown names raise InvalidArgumentError)."""
        unknown = set(changes) - {f.name for f in dataclasses.fields(self)}
        if unknown:
            raise InvalidArgumentError(f"unknown adapt options {sorted(unknown)}")
        return dataclasses.replace(self, **changes) if changes else self

    def to_dict(self) -> dict:
        """Plain Python values (for the weights file's metadata and the checkpoint's match check)."""
        d = dataclasses.asdict(self)
        d["signals"] = list(self.signals)
        return _plain(d)


def _plain(value):
    """Tuples as lists, recursively (what a checkpoint round trip gives back)."""
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


@dataclass(frozen=True)
class AdaptResult:
    """What :func:`adapt` did.

    Attributes:
        output: the weights file written.
        adapted: whether it holds the adapted network (False: the starting network, unchanged).
        improved: whether the label-free check found the adapted model better.
        before, after: the check's figures for the starting and the adapted model.
        steps: optimiser steps trained; scans, heldout: scans given and held out.
        confirmed: confirmed registrations per pass ("base", "round1", ..., "final").
        training_pairs: patch pairs per pool in the last round ("views", "poses").
        seconds: wall time per stage; card: the model card written into the file.
        registrations: each pass's registrations (:class:`~graphite_features.adapt.pseudo.PoseGraph`,
            by pass name): poses between the user's scans that came free with the adaptation
            (``registrations["final"].confirmed`` are the trusted ones; scan indices in the order given).
    """

    output: Path
    adapted: bool
    improved: bool
    before: CheckFigures
    after: CheckFigures
    steps: int
    scans: int
    heldout: int
    confirmed: dict
    training_pairs: dict
    seconds: dict
    card: str
    registrations: dict = field(default_factory=dict, repr=False)


def checkpoint_path(output: str | os.PathLike) -> Path:
    """The checkpoint beside a weights file: ``output`` + ".ckpt"."""
    output = Path(output)
    return output.with_name(output.name + ".ckpt")


def check_output(output: str | os.PathLike) -> Path:
    """``output`` as a Path whose folder exists (created) and can be written; InvalidArgumentError otherwise."""
    path = Path(output)
    if path.is_dir():
        raise InvalidArgumentError(f"output {str(path)!r} is a folder; give a file name")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InvalidArgumentError(f"cannot create the output's folder {str(path.parent)!r}: {exc.strerror}") from None
    if not os.access(path.parent, os.W_OK) or (path.exists() and not os.access(path, os.W_OK)):
        raise InvalidArgumentError(f"output {str(path)!r} cannot be written")
    return path


class _Bars:
    """One tqdm bar per stage on stderr (off without ``progress``, and by itself when stderr is not a terminal)."""

    def __init__(self, progress: bool) -> None:
        self.progress = progress
        self.bar, self.desc = None, None

    def stage(self, desc: str, total: int | None, initial: int = 0):
        from tqdm.auto import tqdm

        self.close()
        self.desc = desc
        self.bar = tqdm(total=total, desc=desc, initial=initial, disable=None if self.progress else True, file=sys.stderr,
                        dynamic_ncols=True, leave=False)
        return self.bar

    def reporter(self, prefix: str):
        """``report(stage, done, total)`` for a registration pass."""
        def report(stage: str, done: int, total: int) -> None:
            desc = f"{prefix}: {stage}"
            if self.bar is None or self.desc != desc:
                self.stage(desc, total)
            self.bar.n = done
            self.bar.refresh()
        return report

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        self.bar, self.desc = None, None


def adapt(scans: Sequence, output: str | os.PathLike, *, weights=None, voxel_size: float | None = None, viewpoint=None,
          config: AdaptConfig | None = None, seed: int = 0, keep_adapted: bool = False, resume: bool = False,
          progress: bool = True, num_threads: int | None = None, command: str | None = None,
          pass_cache: str | os.PathLike | None = None, **changes) -> AdaptResult:
    """Adapt a model to the user's own scans, without labels, and write it as a weights file.

    Args:
        scans: at least 5 scans of one kind (cloud files of any format ``read_point_cloud`` reads,
            or clouds), in any units; only these and the starting weights are read.
        output: the weights file to write (its checkpoint goes beside it, ``OUTPUT.ckpt``).
        weights: the starting model: a bundled name or a weights file (None: the default model).
        voxel_size: the voxel in the scans' units (None: estimated from them).
        viewpoint: the sensor position (x, y, z) of every scan in its own coordinates ((0, 0, 0) for
            scans in their sensor's frame); None: each scan's own (a PCD file's VIEWPOINT) or none.
        config: an :class:`AdaptConfig`; ``**changes`` change its fields by name (``minutes=5``,
            ``signals=("views",)``, ``steps=400``).
        seed: seeds everything (hold-out, views, seeds, batches); a run repeats with the same
            seed and steps.
        keep_adapted: write the adapted network even when the check does not find it better.
        resume: continue from the checkpoint beside ``output`` when there is one (made from the
            same scans, weights, options and seed).
        progress: progress bars on stderr (they turn themselves off when stderr is not a terminal).
        num_threads: CPU threads (None: the idle cores when the run starts).
        command: the command line, kept in the card.
        pass_cache: a folder that keeps the starting model's registration pass, named by what it
            depends on (the prepared scans, the weights, the pass settings, the seed), so several
            runs on the same scans with other signals or steps share it (None: not kept).

    Returns:
        :class:`AdaptResult`.

    Raises:
        InvalidArgumentError, InvalidPointCloudError: bad options or scans (before any long work).
        WeightsError: an unreadable starting model or checkpoint.
        KeyboardInterrupt: after writing the checkpoint.
    """
    t_start = time.perf_counter()
    cfg = (config or AdaptConfig()).with_changes(**changes)
    output = check_output(output)
    start_model, start_meta = load_weights(weights)
    settings = settings_from_metadata(start_meta)
    scanset = load_scans(scans, voxel_size=voxel_size, viewpoint=viewpoint, expects_viewpoint=settings.expects_viewpoint)
    heldout = holdout_split(len(scanset), cfg.holdout, seed)
    train = [s for s in range(len(scanset)) if s not in set(heldout.tolist())]
    threads = resolve_num_threads(num_threads)
    run = _Run(cfg, scanset, start_model, start_meta, heldout, train, seed, threads, progress)
    run.pass_cache = None if pass_cache is None else Path(pass_cache)
    with limit_threads(threads, open3d=True):
        run.begin(checkpoint_path(output), resume, elapsed=time.perf_counter() - t_start)
        try:
            run.passes_and_rounds()
        except KeyboardInterrupt:
            run.save()
            raise
        finally:
            run.bars.close()
        return run.finish(output, keep_adapted, command)


class _Run:
    """The state of one adaptation, checkpointed between stages."""

    def __init__(self, cfg: AdaptConfig, scanset: ScanSet, start_model: GraphiteNet, start_meta: dict, heldout: np.ndarray,
                 train: list[int], seed: int, threads: int, progress: bool) -> None:
        self.cfg, self.scans, self.seed, self.threads = cfg, scanset, seed, threads
        self.start_model, self.start_meta = start_model, start_meta
        self.settings = settings_from_metadata(start_meta)
        self.heldout, self.train = heldout, train
        self.model = copy.deepcopy(start_model)
        self.teacher = start_model.eval()
        for p in self.teacher.parameters():
            p.requires_grad_(False)
        self.bars = _Bars(progress)
        voxel = scanset.voxel
        self.radius = self.settings.patch_radius_voxels * voxel
        self.radii = [self.radius * s for s in self.settings.register_radius_scales]
        self.fingerprint = {"scans": scanset.fingerprint(), "weights": state_dict_checksum(start_model.state_dict()),
                            "config": cfg.to_dict(), "seed": seed}
        self.state: dict = {}
        self.pass_cache: Path | None = None

    # -- checkpoint -------------------------------------------------------------------------------------------
    def begin(self, ckpt: Path, resume: bool, elapsed: float) -> None:
        self.ckpt = ckpt
        if resume and ckpt.is_file():
            state = load_checkpoint(ckpt, "cpu", format_name=CHECKPOINT_FORMAT, version=CHECKPOINT_VERSION,
                                    what="adaptation checkpoint")
            if state.get("fingerprint") != self.fingerprint:
                raise InvalidArgumentError(f"checkpoint {str(ckpt)!r} was written by a run with other scans, weights, options or "
                                           "seed; rerun with the same ones, or delete it to start afresh")
            self.state = state
            self.model.load_state_dict(state["model"])
        else:
            self.state = {"fingerprint": self.fingerprint, "graphs": {}, "described": {}, "plan": None, "step": 0,
                          "optimiser": None, "running": {}, "seconds": {}, "pairs": {}}
        self.seconds["read"] = self.seconds.get("read", 0.0) + elapsed
        # time before this session (earlier sessions' stages and this one's reading); the stages
        # timed from here on are inside ``elapsed()``, so they are not counted twice
        self.prior = sum(self.seconds.values())
        self.t0 = time.perf_counter()

    def elapsed(self) -> float:
        """Seconds this run has taken so far, earlier sessions (before a resume) included."""
        return self.prior + time.perf_counter() - self.t0

    @property
    def seconds(self) -> dict:
        return self.state["seconds"]

    def save(self) -> None:
        self.state["model"] = {k: v.detach().clone() for k, v in self.model.state_dict().items()}
        if hasattr(self, "optimiser"):
            self.state["optimiser"] = self.optimiser.state()
        save_checkpoint(self.ckpt, self.state, format_name=CHECKPOINT_FORMAT, version=CHECKPOINT_VERSION)

    def _timed(self, name: str, t0: float) -> None:
        self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - t0

    # -- stages -----------------------------------------------------------------------------------------------
    def extractor(self, model: GraphiteNet) -> GraphiteExtractor:
        """An extractor describing with ``model`` at the starting model's radius and patch size."""
        return GraphiteExtractor(weights=model, patch_radius=self.radius, patch_size=self.settings.patch_size,
                                 num_threads=self.threads)

    def registration(self, name: str, model: GraphiteNet, scans: Sequence[int]) -> None:
        """A registration pass with ``model`` over ``scans``, stored as ``name`` (skipped when already stored)."""
        if name in self.state["graphs"]:
            return
        t0 = time.perf_counter()
        kept = self._kept_pass() if name == "base" else None
        if kept is not None and kept.is_file():
            stored = load_checkpoint(kept, "cpu", format_name=PASS_FORMAT, version=CHECKPOINT_VERSION, what="kept registration pass")
            self.state["graphs"][name], self.state["described"][name] = stored["graph"], stored["described"]
        else:
            graph, described = registration_pass(self.extractor(model), self.scans.clouds, scans, self.scans.voxel, self.cfg.poses,
                                                 seed=self.seed, progress=self.bars.reporter(f"registering ({name})"))
            self.bars.close()
            self.state["graphs"][name] = graph.to_state()
            self.state["described"][name] = {"descriptors": [torch.from_numpy(d) for d in described.descriptors],
                                             "indices": [torch.from_numpy(i) for i in described.indices]}
            if kept is not None:
                save_checkpoint(kept, {"graph": self.state["graphs"][name], "described": self.state["described"][name]},
                                format_name=PASS_FORMAT, version=CHECKPOINT_VERSION)
        self._timed(f"pass {name}", t0)
        self.save()

    def _kept_pass(self) -> Path | None:
        """Where ``pass_cache`` keeps the starting model's pass over these scans (None without a cache)."""
        if self.pass_cache is None:
            return None
        key = json.dumps([self.fingerprint["scans"], self.fingerprint["weights"], dataclasses.asdict(self.cfg.poses), self.seed,
                          self.radius, self.settings.patch_size])
        return self.pass_cache / f"pass-{hashlib.sha256(key.encode()).hexdigest()[:24]}.pt"

    def graph(self, name: str) -> PoseGraph:
        return PoseGraph.from_state(self.state["graphs"][name])

    def described(self, name: str) -> Described:
        d = self.state["described"][name]
        return Described([t.numpy() for t in d["descriptors"]], [t.numpy() for t in d["indices"]])

    def pools(self, r: int) -> list[PairSet]:
        """The training pairs of round ``r`` (deterministic from the seed and the round's poses)."""
        t0 = time.perf_counter()
        cfg, clouds, voxel = self.cfg, self.scans.clouds, self.scans.voxel
        graph = self.graph("base" if r == 0 else f"round{r}")
        rules = dict(patch_size=self.settings.patch_size, graph=self.model.graph_config)
        pools = []
        if "views" in cfg.signals:
            if "poses" in cfg.signals:
                group, to_group = graph.restricted(self.train).frames()
            else:
                group, to_group = np.arange(len(clouds)), None
            sets = []
            for s in self.train:
                for v in range(cfg.view_pairs):
                    rng = np.random.default_rng([self.seed, 11, r, s, v])
                    sets.append(view_pairs(clouds[s], voxel, rng, count=cfg.view_patches, radius=self.radii[(s + v) % len(self.radii)],
                                           group=int(group[s]), to_group=None if to_group is None else to_group[s],
                                           config=cfg.views, **rules))
            pools.append(("views", PairSet.concat(sets, self.settings.patch_size)))
        if "poses" in cfg.signals:
            pools.append(("poses", pose_pairs(clouds, graph, self.train, voxel, np.random.default_rng([self.seed, 13, r]),
                                              count=cfg.pose_patches, radii=self.radii, patch_size=self.settings.patch_size,
                                              graph_config=self.model.graph_config, config=cfg.poses)))
        self.state["pairs"] = {name: len(p) for name, p in pools}
        self._timed("training data", t0)
        return [p for _, p in pools]

    def plan(self, pools: list[PairSet]) -> dict:
        """The steps of each round: ``steps``, or fewer (at least ``min_steps``) when the rest of the budget holds fewer.

        The rest is the budget less the time spent so far and the stages still to come (the final
        pass as long as the first, each later round's pass in proportion to its scans, its data
        as long as this round's), at the step time of a few trial steps.
        """
        cfg = self.cfg
        rounds = cfg.training_rounds
        per_step = seconds_per_step(self.model, self.teacher, pools, cfg.loop_config, seed=self.seed)
        spent = self.elapsed()
        pass_all = self.seconds.get("pass base", 0.0)
        later = pass_all + (rounds - 1) * (pass_all * len(self.train) / len(self.scans) + self.seconds.get("training data", 0.0))
        fit = math.floor(0.95 * (cfg.minutes * 60.0 - spent - later) / per_step)
        total = min(cfg.steps, max(cfg.min_steps, fit))
        bounds = [round(total * (r + 1) / rounds) for r in range(rounds)]
        return {"total": total, "round_ends": bounds, "seconds_per_step": per_step}

    def passes_and_rounds(self) -> None:
        cfg = self.cfg
        everything = list(range(len(self.scans)))
        self.registration("base", self.teacher, everything)
        for r in range(cfg.training_rounds):
            if r > 0:
                self.registration(f"round{r}", self.model, self.train)
            if self.state["plan"] is not None and self.state["step"] >= self.state["plan"]["round_ends"][r]:
                continue
            pools = self.pools(r)
            if not any(len(p) for p in pools):
                break  # nothing confirmed and no views: no training, the check keeps the starting model
            if self.state["plan"] is None:
                self.state["plan"] = self.plan(pools)
            plan = self.state["plan"]
            if not hasattr(self, "optimiser"):
                self.optimiser = Optimiser.create(self.model, cfg.loop_config, plan["total"], self.state["optimiser"])
            t0 = time.perf_counter()
            bar = self.bars.stage(f"training (round {r + 1} of {cfg.training_rounds})", plan["total"], self.state["step"])

            def on_step(done: int, running: dict, bar=bar) -> None:
                self.state["step"], self.state["running"] = done, running
                bar.update(1)
                if done % 10 == 0:
                    bar.set_postfix({k: f"{v:.3f}" for k, v in running.items()}, refresh=False)
                if done % CHECKPOINT_EVERY == 0:
                    self.save()

            try:
                run_steps(self.model, self.teacher, pools, self.optimiser, config=cfg.loop_config, seed=self.seed,
                          start=self.state["step"], stop=plan["round_ends"][r],
                          running=self.state["running"], on_step=on_step)
            finally:
                self._timed("training", t0)
            self.bars.close()
            self.save()
        if self.state["step"] == 0 and "final" not in self.state["graphs"]:  # nothing trained: the starting model's pass stands
            self.state["graphs"]["final"], self.state["described"]["final"] = self.state["graphs"]["base"], self.state["described"]["base"]
        self.registration("final", self.model, everything)

    def finish(self, output: Path, keep_adapted: bool, command: str | None) -> AdaptResult:
        clouds, voxel = self.scans.clouds, self.scans.voxel
        base, final = self.graph("base"), self.graph("final")
        refs = reference_poses([base, final], self.heldout, clouds, voxel)
        before = figures(base, self.described("base"), clouds, refs, self.heldout, voxel)
        after = figures(final, self.described("final"), clouds, refs, self.heldout, voxel)
        better = improved(before, after) and self.state["step"] > 0
        write_adapted = better or keep_adapted
        confirmed = {name: len(PoseGraph.from_state(g).confirmed) for name, g in self.state["graphs"].items()}
        seconds = {k: round(v, 1) for k, v in self.seconds.items()}
        seconds["total"] = round(self.elapsed(), 1)
        record = {"scans": len(self.scans), "heldout": len(self.heldout), "voxel_size": voxel, "steps": self.state["step"],
                  "signals": list(self.cfg.signals), "config": self.cfg.to_dict(), "seed": self.seed, "before": before.to_dict(),
                  "after": after.to_dict(), "improved": better, "adapted": write_adapted, "confirmed": confirmed,
                  "training_pairs": dict(self.state["pairs"]), "seconds": seconds, "command": command,
                  "starting_weights_sha256": self.fingerprint["weights"]}
        card = adapted_card(self.start_meta, record)
        model = self.model if write_adapted else self.start_model
        kept = {k: v for k, v in self.start_meta.items() if k not in ("inference", "model", "card", "adapt")}
        package_weights(model.eval(), output, settings=self.settings, card=card,
                        metadata={**kept, "adapted_from": self.start_meta.get("model", {}), "adapt": record})
        self.ckpt.unlink(missing_ok=True)
        return AdaptResult(output, write_adapted, better, before, after, self.state["step"], len(self.scans), len(self.heldout),
                           confirmed, dict(self.state["pairs"]), seconds, card,
                           {name: PoseGraph.from_state(g) for name, g in self.state["graphs"].items()})
