"""The recipes of the bundled models: what ``graphite train --recipe NAME`` trains and packages.

A recipe fixes everything a bundled model depends on: the network's size and patch rules, the
training stages and their data, the seed, and the inference settings the weights file carries
(:class:`~graphite_features.weights.ModelSettings`). Running one on this repository's meshes
rebuilds the model; every run is seeded and runs the network on one CPU thread, so a rerun on the
same software repeats the weights.

- ``graphite-scans``: the scan stage alone on synthetic scan fragments of 96 generated rooms of six
  kinds, 5000 steps, the corner score replayed; toldi frames facing the sensor, 128 members spread
  over the ball, widths twice the paper's.
- ``graphite-objects``: the paper's two stages, synthetic corners then pose pairs of the shared
  meshes and procedural shapes; shot frames, 225 nearest members, the paper's widths.
- ``graphite-outdoor``: the scan stage on synthetic outdoor laser scans (parks, forests, yards;
  ``graphite_train.outdoor``) at 5 cm, the corner score replayed; graphite-scans' network, frames,
  members and radius in voxels (16: 0.8 m at 5 cm).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from graphite_features.errors import InvalidArgumentError
from graphite_features.network import GraphConfig, ModelConfig
from graphite_features.threads import limit_threads
from graphite_features.weights import ModelSettings, load_weights, package_weights

from .config import TrainConfig
from .loop import build_stages
from .stage1 import CornerStage
from .trainer import Stage, Trainer


@dataclass(frozen=True)
class Recipe:
    """One bundled model's training run and packaging.

    Attributes:
        name: the model's name.
        config: the run's :class:`~graphite_train.config.TrainConfig` (seed, network, patch rules).
        stages: ``stages(config, mesh_dir, quick)`` -> the stages to run.
        radius_voxels: the patch radius in voxels the model describes with.
        patch_size: its members per patch.
        calibrate: how its radius in point spacings is found: ``"scans"`` (synthetic scan
            fragments at 2.5 cm), ``"outdoor"`` (synthetic outdoor scans at 5 cm) or ``"objects"``
            (the meshes sampled with 1024 points).
        expects_viewpoint: its frames face the sensor.
        voxel_size: the voxel it is evaluated at, in metres (None: unitless objects).
        register_radius_scales: the radii ``register`` describes with, as multiples of its radius.
    """

    name: str
    config: TrainConfig
    stages: Callable[[TrainConfig, Path, bool], list[Stage]]
    radius_voxels: float
    patch_size: int
    calibrate: str
    expects_viewpoint: bool = False
    voxel_size: float | None = None
    register_radius_scales: tuple[float, ...] = (1.0,)

    def settings(self, mesh_dir: Path) -> ModelSettings:
        """The inference settings of the model, its radius in point spacings calibrated afresh."""
        calibrations = {"scans": scan_voxel_per_spacing, "outdoor": outdoor_voxel_per_spacing,
                        "objects": lambda: object_voxel_per_spacing(mesh_dir)}
        ratio = calibrations[self.calibrate]()
        return ModelSettings(patch_radius_voxels=self.radius_voxels, patch_radius_spacings=round(self.radius_voxels * ratio, 2),
                             patch_size=self.patch_size, expects_viewpoint=self.expects_viewpoint, voxel_size=self.voxel_size,
                             register_radius_scales=self.register_radius_scales)


#: The scan generator's settings of ``graphite-scans`` (``graphite_train.scenes.ScanDataConfig`` fields).
SCAN_DATA_FIELDS = dict(num_scenes=96, furniture=(12, 20), clutter=(50, 100),
                        room_kinds=("kitchen", "office", "bedroom", "hotel", "lab", "living"),
                        frame="toldi", sampling="spread", radius=(0.3, 0.5), patch_size=128)
#: Steps of its scan stage, and corner pairs generated for the score replay.
SCAN_STEPS, SCAN_REPLAY_CORNERS = 5000, 2000


def _doubled(model: ModelConfig) -> ModelConfig:
    """The paper's network with every hidden width doubled (the score's width-1 output kept)."""
    keypoint = tuple((w * 2 if i < len(model.keypoint) - 1 else w, k) for i, (w, k) in enumerate(model.keypoint))
    return ModelConfig(trunk=tuple((w * 2, k) for w, k in model.trunk), keypoint=keypoint,
                       descriptor_hidden=model.descriptor_hidden * 2)


def _scan_stages(cfg: TrainConfig, mesh_dir: Path, quick: bool) -> list[Stage]:
    from .scenes import ScanDataConfig, ScanStage

    fields = dict(SCAN_DATA_FIELDS, **(dict(num_scenes=2, fragments_per_scene=4, patches_per_pair=8) if quick else {}))
    corners = CornerStage(steps=0, num_corners=48 if quick else SCAN_REPLAY_CORNERS, batch_size=cfg.batch_size, graph=cfg.graph)
    return [ScanStage(steps=40 if quick else SCAN_STEPS, mesh_dir=mesh_dir, data=ScanDataConfig(**fields), replay=corners,
                      replay_weight=cfg.stage2_score_replay, batch_size=cfg.batch_size)]


#: The outdoor generator's settings of ``graphite-outdoor`` (``graphite_train.outdoor.OutdoorDataConfig`` fields;
#: the rest its defaults: park, forest and yard scenes in turn, 3 in 4 scanned by a tilting line scanner): 49k patch
#: pairs (a 240 MB cache) built in about 10 min of CPU; a step of 64 pairs takes 0.3 s on one thread, so the run,
#: with the 2000 replayed corners, takes about an hour.
OUTDOOR_DATA_FIELDS = dict(num_scenes=64, scans_per_scene=16, max_pairs_per_scene=24, patches_per_pair=32, patch_size=128,
                           radius_voxels=(12.0, 20.0), frame="toldi", sampling="spread")
#: Steps of its scan stage.
OUTDOOR_STEPS = 10000


def _outdoor_stages(cfg: TrainConfig, mesh_dir: Path, quick: bool) -> list[Stage]:
    from .outdoor import OutdoorDataConfig
    from .scenes import ScanStage

    fields = dict(OUTDOOR_DATA_FIELDS, **(dict(num_scenes=2, scans_per_scene=4, scene_kinds=("park", "yard"), patches_per_pair=8)
                                          if quick else {}))
    corners = CornerStage(steps=0, num_corners=48 if quick else SCAN_REPLAY_CORNERS, batch_size=cfg.batch_size, graph=cfg.graph)
    return [ScanStage(steps=40 if quick else OUTDOOR_STEPS, data=OutdoorDataConfig(**fields), replay=corners,
                      replay_weight=cfg.stage2_score_replay, batch_size=cfg.batch_size)]


def _object_stages(cfg: TrainConfig, mesh_dir: Path, quick: bool) -> list[Stage]:
    return build_stages(cfg, mesh_dir)


RECIPES: dict[str, Recipe] = {
    "graphite-scans": Recipe(
        name="graphite-scans",
        config=TrainConfig(seed=0, graph=GraphConfig(frame="toldi", sampling="spread"), model=_doubled(ModelConfig())),
        stages=_scan_stages, radius_voxels=16.0, patch_size=SCAN_DATA_FIELDS["patch_size"], calibrate="scans", expects_viewpoint=True, voxel_size=0.025,
        register_radius_scales=(1.0, 0.75, 0.5)),
    "graphite-objects": Recipe(
        name="graphite-objects", config=TrainConfig(), stages=_object_stages, radius_voxels=10.0,
        patch_size=TrainConfig.patch_size, calibrate="objects"),
    "graphite-outdoor": Recipe(
        name="graphite-outdoor",
        config=TrainConfig(seed=0, graph=GraphConfig(frame="toldi", sampling="spread"), model=_doubled(ModelConfig())),
        stages=_outdoor_stages, radius_voxels=16.0, patch_size=OUTDOOR_DATA_FIELDS["patch_size"], calibrate="outdoor",
        expects_viewpoint=True, voxel_size=0.05, register_radius_scales=(1.0, 0.75, 0.5)),
}


def recipe(name: str, *, seed: int | None = None, quick: bool = False, **changes) -> Recipe:
    """The recipe ``name`` with its TrainConfig changed: ``seed``, ``quick`` (a smoke run of a few
    steps) and any other TrainConfig field in ``changes``.

    Raises:
        InvalidArgumentError: an unknown recipe or TrainConfig field.
    """
    if name not in RECIPES:
        raise InvalidArgumentError(f"unknown recipe {name!r}; recipes: {', '.join(RECIPES)}")
    base = RECIPES[name]
    if quick:
        q = TrainConfig.quick()
        changes = {**{f: getattr(q, f) for f in ("stage1_corners", "stage1_steps", "stage2_pairs", "stage2_steps",
                                                 "num_procedural", "batch_size", "checkpoint_every", "stage2_seeds")},
                   **changes}
    if seed is not None:
        changes["seed"] = seed
    unknown = set(changes) - {f.name for f in dataclasses.fields(TrainConfig)}
    if unknown:
        raise InvalidArgumentError(f"unknown training options {sorted(unknown)}")
    return dataclasses.replace(base, config=dataclasses.replace(base.config, **changes))


def run_recipe(rec: Recipe, output: str | Path, *, mesh_dir: str | Path, cache_dir: str | Path | None = None,
               card: str | None = None, quick: bool = False, device: str = "cpu", resume: bool = False,
               progress: bool = True, stop_after: int | None = None, command: str | None = None) -> dict | None:
    """Train ``rec`` and write its packaged weights file to ``output``.

    Args:
        rec: from :func:`recipe`.
        output: the weights file; its checkpoint is ``output`` + ".ckpt".
        mesh_dir: the shared meshes (training share only: the held-out split is kept out).
        cache_dir: where generated training sets are cached (default: ``cache`` beside ``output``).
        card: the model card's Markdown to package with it (without one the file's card fields
            say only its name, that it was retrained, and the command).
        quick: the recipe's smoke-test data sizes.
        device: "cpu" (default), "cuda" or "auto".
        resume: continue from the checkpoint beside ``output``.
        progress: progress bars with the running losses.
        stop_after: stop after this many steps, leaving a checkpoint and no weights file.
        command: the command line that ran it, kept in the file's metadata.

    Returns:
        The trainer's history, or None when ``stop_after`` stopped it.
    """
    mesh_dir = Path(mesh_dir)
    if not mesh_dir.is_dir():
        raise InvalidArgumentError(f"mesh_dir {str(mesh_dir)!r} is not a folder of meshes")
    output = Path(output)
    cache = Path(cache_dir) if cache_dir is not None else output.parent / "cache"
    t0 = time.perf_counter()
    with limit_threads(1):
        trainer = Trainer(rec.stages(rec.config, mesh_dir, quick), rec.config, device=device, progress=progress)
        history = trainer.run(output, cache_dir=cache, resume=resume, stop_after=stop_after)
    if stop_after is not None and not output.is_file():
        return None
    model, metadata = load_weights(output)
    metadata.update(recipe=rec.name, quick=quick, wall_s=round(time.perf_counter() - t0, 1),
                    **({"command": command} if command else {}))
    fields = {"name": rec.name, "version": "retrained", "recipe": command or f"graphite train --recipe {rec.name}"}
    package_weights(model, output, settings=rec.settings(mesh_dir), card=card, fields=fields, metadata=metadata)
    return history


def scan_voxel_per_spacing(rooms: int = 2, seed: int = 0) -> float:
    """Median voxel / point spacing of synthetic scan fragments (the trainer's generator, 2.5 cm)."""
    from graphite_features.patches import point_spacing

    from .scenes.fragments import room_fragments
    from .scenes.fusion import FRAGMENT_VOXEL
    from .scenes.layout import make_room

    rng = np.random.default_rng(seed)
    ratios = [FRAGMENT_VOXEL / point_spacing(f.points) for _ in range(rooms) for f in room_fragments(make_room(rng), rng)]
    return float(np.median(ratios))


def outdoor_voxel_per_spacing(scenes: int = 2, seed: int = 0) -> float:
    """Median voxel / point spacing of synthetic outdoor scans (the outdoor generator's parks and forests at 5 cm,
    scanned by the tilting scanner, as the ETH scans are)."""
    from graphite_features.patches import point_spacing

    from .outdoor.dataset import OutdoorDataConfig, scene_scans

    cfg = OutdoorDataConfig(scans_per_scene=4, scene_kinds=("park", "forest")).scanned_by("tilting")
    ratios = [cfg.voxel / point_spacing(f.points) for s in range(scenes) for f in scene_scans(cfg, np.random.default_rng([seed, s]), s).scans]
    return float(np.median(ratios))


def object_voxel_per_spacing(mesh_dir: Path, points: int = 1024, seed: int = 0) -> float:
    """Median of ``estimate_voxel_size`` / point spacing over the meshes sampled with ``points`` points."""
    import trimesh

    from graphite_features.patches import point_spacing
    from graphite_features.registration import estimate_voxel_size

    ratios = []
    for path in sorted(Path(mesh_dir).glob("*.ply")):
        mesh = trimesh.load(path, force="mesh")
        pts, _ = trimesh.sample.sample_surface(mesh, points, seed=seed)
        pts = np.asarray(pts, dtype=np.float64)
        ratios.append(estimate_voxel_size(pts) / point_spacing(pts))
    return float(np.median(ratios))


def repackage(weights: str | Path, output: str | Path, *, recipe_name: str, card: str, mesh_dir: str | Path) -> Path:
    """Write ``weights`` again with recipe ``recipe_name``'s settings and ``card``; the network is unchanged."""
    rec = recipe(recipe_name)
    model, metadata = load_weights(weights)
    return package_weights(model, output, settings=rec.settings(Path(mesh_dir)), card=card, metadata=metadata)
