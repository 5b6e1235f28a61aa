"""``graphite demo``: register the bundled real 3DMatch scan pair and report errors against ground truth."""

from __future__ import annotations

import importlib.resources
import sys
import time
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from .errors import InvalidArgumentError
from .metrics import registration_success, relative_pose_errors
from .registration import default_extractor, register

__all__ = ["load_sample_pair", "run_demo"]
#: The sample pair's voxel (metres).
SAMPLE_VOXEL = 0.025
#: Patches described once, untimed, before the timed runs: the first call of a process pays for
#: torch's and Open3D's start-up, which a program registering many scans pays once.
WARM_UP_PATCHES = 64


def load_sample_pair() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The bundled sample: a real 3DMatch fragment pair at 2.5 cm, (N, 3) and (M, 3) float32 in
    metres, and the (4, 4) ground truth mapping source into target (GeoTransformer demo data, MIT)."""
    path = importlib.resources.files("graphite_features") / "data" / "sample_pair.npz"
    with importlib.resources.as_file(path) as p, np.load(p) as z:
        return z["source"], z["target"], z["T_gt"]


def run_demo(out_dir: str | Path = "graphite_demo", quiet: bool = False, features: str = "both", *,
             weights=None, plot: bool = True) -> int:
    """Register the sample pair with each feature kind, print errors and times, return 0 if every run succeeded.

    Loading the model and a first small call (the process's start-up cost) are timed and printed
    apart; each registration is then timed alone, so the times printed are what ``register``
    costs a program that registers many scans.

    Writes ``transformation_<kind>.txt`` (4x4, maps source into target) for every kind run, and
    ``before_after.png`` (see :func:`graphite_features.viz.plot_registration`) of the first kind
    run (Graphite when ``features="both"``), plus ``before_after_fpfh.png`` with ``"both"``.

    Args:
        out_dir: output folder (created).
        quiet: no report and no progress bar.
        features: "graphite", "fpfh" or "both".
        weights: a bundled model's name, a weights file or a GraphiteNet (default: the default model).
        plot: write the pictures (needs matplotlib; skipped with a note on stderr without it).
    """
    if features not in ("graphite", "fpfh", "both"):
        raise InvalidArgumentError(f"features must be 'graphite', 'fpfh' or 'both', got {features!r}")
    src, tgt, gt = load_sample_pair()
    kinds = ("graphite", "fpfh") if features == "both" else (features,)
    # a bad name or file fails here, before any work
    t0 = time.perf_counter()
    extractor = default_extractor(SAMPLE_VOXEL, weights) if "graphite" in kinds else None
    if extractor is not None:
        extractor.replace(viewpoint=(0.0, 0.0, 0.0)).compute_descriptors(src, seeds=WARM_UP_PATCHES)
    load_seconds = time.perf_counter() - t0
    if plot:
        from . import viz

        try:
            viz.check_image_path("before_after.png")  # imports matplotlib
        except ImportError as exc:
            print(f"graphite demo: note: no pictures: {exc}", file=sys.stderr)
            plot = False
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    ok, written = True, []
    if not quiet:
        print(f"sample pair: source {len(src)} points, target {len(tgt)} points (3DMatch, metres, each in its own "
              f"camera's frame, so the sensor is at the origin of both)")
        if extractor is not None:
            scales = extractor.options.radius_scales
            voxels = _spoken_list([f"{extractor.settings.patch_radius_voxels * s:g}" for s in scales])
            metres = _spoken_list([f"{extractor.patch_radius * s:g}" for s in scales])
            print(f"Graphite model: {extractor!r}\n  patches of {voxels} voxels = {metres} m; loaded and warmed up in "
                  f"{load_seconds:.2f} s (once per process, not in the times below)")
        print("both methods run register's stages: downsample, describe, match, consistency filter, RANSAC, ICP; Graphite "
              "first describes 500 patches at one radius and goes straight to ICP when their pose is well supported")
    bar = tqdm(kinds, desc="registering", unit="run", disable=True if quiet else None, file=sys.stderr, leave=False)
    for i, kind in enumerate(bar):
        bar.set_postfix_str(kind)
        stages = set()
        t0 = time.perf_counter()
        result = register(src, tgt, voxel_size=SAMPLE_VOXEL, features=extractor if kind == "graphite" else kind,
                          seed=0, viewpoint=(0.0, 0.0, 0.0), progress=lambda stage, done, total, stages=stages: stages.add(stage))
        seconds = time.perf_counter() - t0
        settled = "  (settled by the first pass)" if "first pass" in stages and "RANSAC" not in stages else ""
        T = np.asarray(result.transformation)
        rre, rte = relative_pose_errors(T, gt)
        success = registration_success(T, gt)
        ok &= success
        np.savetxt(out_dir / f"transformation_{kind}.txt", T)
        written.append(f"transformation_{kind}.txt")
        if plot:
            name = "before_after.png" if i == 0 else f"before_after_{kind}.png"
            viz.plot_registration(src, tgt, T, out_dir / name,
                                  title=f"bundled 3DMatch pair, {kind}: rotation error {rre:.1f} deg, "
                                        f"translation error {rte:.2f} m")
            written.append(name)
        if not quiet:
            bar.write(f"{kind:9s} rotation error {rre:6.2f} deg  translation error {rte:.3f} m  "
                      f"fitness {result.fitness:.3f}  time {seconds:.2f} s  {'success' if success else 'FAILED'}{settled}",
                      file=sys.stdout)
    if not quiet:
        print(f"wrote {', '.join(written)} in {out_dir}")
    return 0 if ok else 1


def _spoken_list(items: list[str]) -> str:
    """``["16", "12", "8"]`` -> ``"16, 12 and 8"``."""
    return items[0] if len(items) == 1 else ", ".join(items[:-1]) + " and " + items[-1]
