"""Patches per cloud against registration recall and time, on fixed pairs of the validation scenes.

Pairs: ``--pairs`` records spread evenly over each scene's ``3DMatch/gt.log`` (and
``3DLoMatch/gt.log`` with ``--lists 3DMatch 3DLoMatch``), for every ``3dmatch_*`` scene under
``data/scans`` (or ``--scenes``). A record ``i j`` and T (4, 4) maps fragment j into fragment i's
frame, so ``register(j, i)`` should return T. Every setting runs ``register`` with its defaults
(the sensor at each fragment's origin) except the one changed: patches per cloud (farthest-point
seeds), the paper's score filter S > 0.2, and FPFH + RANSAC + ICP beside them on the same pairs
in the same run. Success: the 3DMatch rule (RRE < 15 deg, RTE < 0.3 m). The recall of a list is
the mean over its scenes (each scene's own recall beside it). Validation data only: nothing here
trains.

    python -m graphite_bench.seed_curve [--pairs 12] [--lists 3DMatch 3DLoMatch] [--seeds 500 1000 2000]
        [--score-seeds 2000] [--radius-scales 1 0.75] [--ransac-iterations N] [--ransac-confidence C] [--ransac-evaluation-points N]
        [--estimator consensus|ransac] [--consistency-filter [F ...] [--filtered-only]] [--one-way] [--threads 1] [--scenes NAME ...] [--json F]

``--ransac-iterations`` / ``--ransac-confidence`` change RANSAC's stopping criteria for every setting,
FPFH's included (``RegistrationConfig.max_iteration`` / ``confidence``), ``--ransac-evaluation-points`` the
source points it scores hypotheses on (``RegistrationConfig.ransac_evaluation_points``), ``--estimator``
the estimator after matching (``RegistrationConfig.estimator``). ``--consistency-filter F ...`` runs
every setting also with ``RegistrationConfig.consistency_filter`` on at each distance factor F (voxels;
none given: the config's, 4), a row each; ``--filtered-only`` drops the unfiltered rows of the Graphite
settings. ``--one-way`` runs every setting on one-way matches instead of
mutual ones (``register(mutual_filter=False)``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"


def spread_pairs(records: list, count: int) -> list:
    """``count`` records spread evenly over ``records`` (all of them when there are fewer)."""
    if count >= len(records):
        return list(records)
    return [records[k] for k in np.linspace(0, len(records) - 1, count).round().astype(int)]


def add_pair_options(ap: argparse.ArgumentParser, lists: list[str]) -> None:
    """``--data``, ``--scenes``, ``--lists`` (default ``lists``) and ``--pairs``: which validation pairs a run takes."""
    from .threedmatch import PAIR_LISTS

    ap.add_argument("--data", default=str(DATA))
    ap.add_argument("--scenes", nargs="+", default=None, help="scene folders (default: every 3dmatch_* scene)")
    ap.add_argument("--lists", nargs="+", default=lists, choices=list(PAIR_LISTS))
    ap.add_argument("--pairs", type=int, default=12, help="pairs per scene and list, spread over the list (default 12)")


def scenes_of(args: argparse.Namespace) -> list[str]:
    """The scenes of :func:`add_pair_options`' arguments; exits naming the folder when there are none."""
    from .threedmatch import find_scenes

    scenes = args.scenes or find_scenes(args.data)
    if not scenes:
        raise SystemExit(f"no 3dmatch_* scenes under {args.data}")
    return scenes


def curve_settings(ext, seed_counts: list[int], score_seeds: list[int], *, fpfh: bool = True,
                   radius_scales: tuple[float, ...] | None = None, config=None,
                   consistency_factors: tuple[float, ...] = (), mutual: bool = True,
                   filtered_only: bool = False) -> list[tuple[str, dict]]:
    """(name, ``register`` keyword arguments) of every row of :func:`run_curve`, in run order; ``ext``: the
    Graphite extractor the patch counts are set on."""
    import dataclasses

    import graphite_features as gf

    base = config or gf.RegistrationConfig()
    plain = dataclasses.replace(base, consistency_filter=False)  # rows not named "filtered" are not, whatever the default
    settings = [("fpfh (5 voxels)", dict(features="fpfh", config=plain))] if fpfh else []
    settings += [(f"graphite {n} patches", dict(features=ext.replace(num_seeds=n), config=plain)) for n in seed_counts]
    settings += [(f"graphite {n} patches, S > 0.2", dict(features=ext.replace(num_seeds=n), min_score=0.2, config=plain))
                 for n in score_seeds]
    if radius_scales is not None:
        settings += [(f"graphite {n} patches, radii x {' '.join(f'{r:g}' for r in radius_scales)}",
                      dict(features=ext.replace(num_seeds=n, radius_scales=radius_scales), config=plain))
                     for n in seed_counts]
    if consistency_factors:
        filtered = [(f, dataclasses.replace(base, consistency_filter=True, consistency_distance_factor=f))
                    for f in consistency_factors]
        settings = [row for name, options in settings
                    for row in ([] if filtered_only and name.startswith("graphite") else [(name, options)])
                    + [(f"{name}, filtered {f:g} v", dict(options, config=c)) for f, c in filtered]]
    suffix = "" if mutual else ", one-way"
    settings = [(f"{name}{suffix}", dict(options, mutual_filter=mutual)) for name, options in settings]
    return settings


def run_curve(data: Path, scenes: list[str], lists: list[str], pairs_per_list: int, seed_counts: list[int],
              score_seeds: list[int], threads: int, log=print, fpfh: bool = True,
              radius_scales: tuple[float, ...] | None = None, config=None, consistency_factors: tuple[float, ...] = (), mutual: bool = True,
              filtered_only: bool = False) -> list[dict]:
    """One row per (setting, list): ``recall`` (mean over scenes), ``per_scene``, times, successes.
    ``config``: the :class:`~graphite_features.RegistrationConfig` of every ``register`` call (None: the default);
    ``consistency_factors``: every setting also with ``consistency_filter=True`` at each of these
    ``consistency_distance_factor`` values (its name ending in ", filtered F v"; ``filtered_only``: the
    Graphite settings without their unfiltered rows); ``mutual``: ``register``'s ``mutual_filter`` for every setting (False: names end in ", one-way")."""
    import graphite_features as gf
    from graphite_features.metrics import registration_success
    from graphite_features.registration import default_extractor

    from .threedmatch import SCANS, VOXEL, read_gt_log

    clouds: dict[tuple[str, int], np.ndarray] = {}

    def cloud(scene: str, k: int) -> np.ndarray:
        if (scene, k) not in clouds:
            clouds[scene, k] = np.load(Path(data) / SCANS / scene / f"cloud_bin_{k}.npy").astype(np.float64)
        return clouds[scene, k]

    pairs = {(scene, name): spread_pairs(read_gt_log(Path(data) / SCANS / scene / name / "gt.log"), pairs_per_list)
             for scene in scenes for name in lists}
    settings = curve_settings(default_extractor(VOXEL, num_threads=threads), seed_counts, score_seeds, fpfh=fpfh,
                              radius_scales=radius_scales, config=config, consistency_factors=consistency_factors,
                              mutual=mutual, filtered_only=filtered_only)
    rows = []
    for name, options in settings:
        for list_name in lists:
            per_scene, times, successes = {}, [], {}
            for scene in scenes:
                ok = []
                for i, j, T in pairs[scene, list_name]:
                    t0 = time.perf_counter()
                    result = gf.register(cloud(scene, j), cloud(scene, i), voxel_size=VOXEL, num_threads=threads,
                                         viewpoint=(0.0, 0.0, 0.0), **options)
                    times.append(time.perf_counter() - t0)
                    ok.append(registration_success(result, T))
                per_scene[scene], successes[scene] = float(np.mean(ok)), ok
            row = {"setting": name, "list": list_name, "recall": float(np.mean(list(per_scene.values()))),
                   "per_scene": per_scene, "pairs": sum(len(v) for v in successes.values()), "successes": successes,
                   "median_s": float(np.median(times)), "mean_s": float(np.mean(times)), "load": os.getloadavg()[0]}
            rows.append(row)
            scenes_text = "  ".join(f"{s.removeprefix('3dmatch_')} {r:.2f}" for s, r in per_scene.items())
            log(f"{name:30s} {list_name:9s} recall {row['recall']:.3f} ({scenes_text})  mean {row['mean_s']:.2f} s  "
                f"median {row['median_s']:.2f} s  load {row['load']:.1f}")
    return rows


def ransac_config(ap: argparse.ArgumentParser, iterations: int | None, confidence: float | None,
                  evaluation_points: int | None = None, estimator: str | None = None):
    """The default RegistrationConfig with RANSAC's stopping criteria, evaluation sample and the estimator changed
    where given; a bad value is a usage error."""
    import dataclasses

    from graphite_features import RegistrationConfig
    from graphite_features.errors import InvalidArgumentError

    changes = {k: v for k, v in (("max_iteration", iterations), ("confidence", confidence),
                                 ("ransac_evaluation_points", evaluation_points), ("estimator", estimator)) if v is not None}
    try:
        return dataclasses.replace(RegistrationConfig(), **changes)
    except InvalidArgumentError as error:
        ap.error(str(error))


def consistency_factors(ap: argparse.ArgumentParser, given: list[float] | None) -> tuple[float, ...]:
    """``--consistency-filter``'s distance factors: () when absent, the config's default when given bare."""
    from graphite_features import RegistrationConfig
    from graphite_features.errors import InvalidArgumentError

    if given is None:
        return ()
    factors = tuple(given) or (RegistrationConfig().consistency_distance_factor,)
    for f in factors:
        try:
            RegistrationConfig(consistency_distance_factor=f)
        except InvalidArgumentError as error:
            ap.error(str(error))
    return factors


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    ap = argparse.ArgumentParser(prog=prog or "python -m graphite_bench.seed_curve", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_pair_options(ap, ["3DMatch"])
    ap.add_argument("--no-fpfh", action="store_true", help="skip the FPFH reference row")
    ap.add_argument("--seeds", type=int, nargs="+", default=[500, 1000, 2000])
    ap.add_argument("--score-seeds", type=int, nargs="*", default=[2000],
                    help="patch counts also run with the paper's score filter S > 0.2")
    ap.add_argument("--radius-scales", type=float, nargs="+", default=None, metavar="S",
                    help="also run every patch count with these patch radii side by side (multiples of the model's)")
    ap.add_argument("--ransac-iterations", type=int, default=None, metavar="N",
                    help="RANSAC's iteration cap for every setting (default: RegistrationConfig's, 100000)")
    ap.add_argument("--ransac-confidence", type=float, default=None, metavar="C",
                    help="RANSAC's confidence for every setting (default: RegistrationConfig's, 0.999)")
    ap.add_argument("--ransac-evaluation-points", type=int, default=None, metavar="N",
                    help="RANSAC scores hypotheses on N source points besides the correspondences' own, for every "
                         "setting (RegistrationConfig.ransac_evaluation_points; default: the config's)")
    ap.add_argument("--estimator", default=None, choices=("consensus", "ransac"),
                    help="RegistrationConfig.estimator for every setting (default: the config's, consensus)")
    ap.add_argument("--consistency-filter", type=float, nargs="*", default=None, metavar="F",
                    help="run every setting also with RegistrationConfig.consistency_filter on, at each distance "
                         "factor F in voxels (none given: the config's)")
    ap.add_argument("--filtered-only", action="store_true",
                    help="with --consistency-filter: only the filtered rows of the Graphite settings (FPFH keeps both)")
    ap.add_argument("--one-way", action="store_true", help="one-way matches for every setting (mutual_filter=False)")
    ap.add_argument("--threads", type=int, default=1, help="threads for every setting (default 1)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    config = ransac_config(ap, args.ransac_iterations, args.ransac_confidence, args.ransac_evaluation_points,
                           args.estimator)
    scenes = scenes_of(args)
    print(f"scenes {', '.join(scenes)}; lists {', '.join(args.lists)}; {args.pairs} pairs each; threads {args.threads}; "
          f"load {os.getloadavg()[0]:.1f}")
    rows = run_curve(Path(args.data), scenes, args.lists, args.pairs, args.seeds, args.score_seeds, args.threads,
                     fpfh=not args.no_fpfh, radius_scales=None if args.radius_scales is None else tuple(args.radius_scales),
                     config=config, consistency_factors=consistency_factors(ap, args.consistency_filter), mutual=not args.one_way,
                     filtered_only=args.filtered_only)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
