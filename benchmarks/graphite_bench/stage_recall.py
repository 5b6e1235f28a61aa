"""``register``'s registration recall with each estimator, on descriptors described once and cached.

Pairs: ``--pairs`` records spread evenly over each validation scene's pair lists (every record of a
shorter list), as :mod:`graphite_bench.seed_curve` spreads them; ``register(j, i)`` should return
the record's T (fragment j is the source). Every fragment is prepared, its patches picked (source:
seed ``--seed``; target: ``--seed + 1``) and described exactly as ``register(voxel_size=0.025,
viewpoint=(0, 0, 0))`` does (:class:`graphite_bench.described.Described`), once, and kept on disk
under ``--cache``; each variant then runs ``register``'s stages after describing
(:func:`graphite_features.registration.register_described`) on them, so it costs only matching and
estimation, and gives ``register``'s result exactly. A second pass (``dense_pass``) describes its
extra patches through the same cache.

Each variant is a :class:`~graphite_features.RegistrationConfig` (``--variants``, names from
:data:`VARIANTS`), run with Graphite (the default model) and with FPFH, or with any bundled model or
weights file (``--features``: describing follows that model's own settings, as ``register(features=...)``). Success:
RRE < 15 deg and RTE < 0.3 m. Recall is the mean over the scenes; each variant's difference from the
first variant is given with its standard error, paired over pairs (the scene-mean of per-pair
differences; its variance the scene-weighted sum of each scene's variance over its pair count).
The variants run one pair at a time, each pair's order the previous one's reversed, so that
their times share the machine's load. Times a pair: ``stage`` is the measured time of the stages
after describing; ``register`` adds the describing seconds recorded when the descriptors were
computed (the dense pass's when it ran) and is an estimate; ``--end-to-end`` runs ``register``
itself instead (no cache) for wall-clock times. Each variant after the first also gives the median
over pairs of its ``register`` time over the first's.
Validation data only.

    python -m graphite_bench.stage_recall [--pairs 50] [--lists 3DMatch 3DLoMatch] [--variants ransac consensus ...]
        [--features graphite fpfh MODEL_OR_FILE ...] [--cache runs/stage_cache] [--end-to-end] [--json F]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from graphite_features import list_models

from .seed_curve import add_pair_options, scenes_of, spread_pairs

#: Named estimator variants: ``RegistrationConfig`` changes, and whether the sensors are given to
#: the estimator (its free-space check); descriptors are ``register``'s defaults for every one.
#: ``consensus`` is ``register``'s default estimator.
VARIANTS: dict[str, tuple[dict, bool]] = {
    "ransac": ({"estimator": "ransac"}, True),
    "consensus": ({"estimator": "consensus"}, True),
    "consensus-no-free-space": ({"estimator": "consensus"}, False),
    "consensus-k2": ({"estimator": "consensus", "match_candidates": 2}, True),
    "consensus-dense": ({"estimator": "consensus", "dense_pass": True}, True),
    "no-cascade": ({"estimator": "consensus", "cascade": False}, True),
    "icp-3000": ({"estimator": "consensus", "icp_points": 3000}, True),
}
VOXEL = 0.025
SENSOR = (0.0, 0.0, 0.0)


def variant_config(name: str, base=None):
    """(RegistrationConfig, sensors given) of a :data:`VARIANTS` name."""
    import graphite_features as gf

    changes, sensors = VARIANTS[name]
    return dataclasses.replace(base or gf.RegistrationConfig(), **changes), sensors


def validation_pairs(data: Path, scenes: list[str], lists: list[str], count: int) -> list[tuple[str, str, int, int, np.ndarray]]:
    """(scene, list, i, j, T) of ``count`` records spread over each scene's list."""
    from .threedmatch import SCANS, read_gt_log

    return [(scene, name, i, j, T) for scene in scenes for name in lists
            for i, j, T in spread_pairs(read_gt_log(Path(data) / SCANS / scene / name / "gt.log"), count)]


def fragment(data: Path, scene: str, k: int) -> Path:
    from .threedmatch import SCANS

    return Path(data) / SCANS / scene / f"cloud_bin_{k}.npy"


def register_cached(described, source: Path, target: Path, config, *, sensors: bool = True, seed: int = 0,
                    stages: set | None = None):
    """``register(source, target, voxel_size=described.voxel, viewpoint=...)`` from cached descriptors:
    (RegistrationResult, seconds of the stages after describing, describing seconds recorded). ``stages``,
    if given, receives the names of the stages that ran (no "RANSAC": the cascade's first pass was accepted)."""
    from graphite_features.registration import register_described

    quick = [described.first_pass(source, seed), described.first_pass(target, seed + 1)]
    first_pass = None if None in quick else tuple((q.descriptors, q.indices) for q in quick)
    first_s, first_t = described.describe(source, seed), described.describe(target, seed + 1)
    spent = [first_s.seconds + first_t.seconds, 0.0]  # describing recorded, time inside more()
    stages = set() if stages is None else stages

    def more():
        t0 = time.perf_counter()
        out = []
        for path, first, s in ((source, first_s, seed), (target, first_t, seed + 1)):
            extra = np.setdiff1d(described.seeds(path, s, scale=2), first.seeds)
            d = described.describe(path, s, seeds=extra)
            spent[0] += d.seconds
            out.append((d.descriptors, d.indices))
        spent[1] += time.perf_counter() - t0
        return tuple(out)

    t0 = time.perf_counter()
    result = register_described(first_s.cloud, first_t.cloud, (first_s.descriptors, first_s.indices),
                                (first_t.descriptors, first_t.indices), described.voxel, first_pass=first_pass, more=more,
                                seed=seed, viewpoint=SENSOR if sensors else None, config=config, num_threads=1,
                                progress=lambda stage, done, total: stages.add(stage))
    if first_pass is not None and "RANSAC" not in stages:  # settled by the first pass: only its patches were described
        spent[0] = sum(q.seconds for q in quick)
    # else register described the first pass, then the rest reusing it: about describing everything at once
    return result, time.perf_counter() - t0 - spent[1], spent[0]


def paired_difference(successes: dict[str, list[bool]], reference: dict[str, list[bool]]) -> tuple[float, float]:
    """(difference of the scene-mean recalls, its standard error paired over pairs)."""
    means, variances = [], []
    for scene, ok in successes.items():
        d = np.asarray(ok, dtype=float) - np.asarray(reference[scene], dtype=float)
        means.append(d.mean())
        variances.append(d.var(ddof=1) / len(d) if len(d) > 1 else 0.0)
    return float(np.mean(means)), float(np.sqrt(np.sum(variances)) / len(means))


def run(data: Path, scenes: list[str], lists: list[str], count: int, variants: list[str], features: list[str], *,
        cache: str | None, end_to_end: bool = False, seed: int = 0, log=print) -> list[dict]:
    """One row per (features, variant, list): recall (scene mean), per scene, successes, times, and the
    paired difference from the first variant with the same features."""
    import graphite_features as gf
    from graphite_features.metrics import registration_success, relative_pose_errors

    from .described import Described

    pairs = validation_pairs(data, scenes, lists, count)
    rows = []
    for feat in features:
        described = Described(feat, VOXEL, SENSOR, folder=cache)
        configs = {name: variant_config(name) for name in variants}
        for list_name in lists:
            found = {name: ({}, [], []) for name in variants}  # successes per scene, stage seconds, register seconds
            first = {name: [] for name in variants}  # per pair: the cascade's first pass was accepted
            errors = {name: [] for name in variants}  # per pair: (RRE deg, RTE m)
            listed = [p for p in pairs if p[1] == list_name]
            for n, (scene, _, i, j, T) in enumerate(listed):
                src, tgt = fragment(data, scene, j), fragment(data, scene, i)
                # one pair at a time, every variant, in turn first: the variants' times share the machine's load
                for name in (variants if n % 2 == 0 else variants[::-1]):
                    config, sensors = configs[name]
                    ran = set()
                    if end_to_end:
                        t0 = time.perf_counter()
                        result = gf.register(np.load(src).astype(np.float64), np.load(tgt).astype(np.float64), VOXEL,
                                             features=feat, seed=seed, viewpoint=SENSOR if sensors else None,
                                             config=config, num_threads=1, progress=lambda stage, done, total, ran=ran: ran.add(stage))
                        stage, total = float("nan"), time.perf_counter() - t0
                    else:
                        result, stage, describing = register_cached(described, src, tgt, config, sensors=sensors, seed=seed,
                                                                    stages=ran)
                        total = stage + describing
                    first[name].append("RANSAC" not in ran)
                    errors[name].append(relative_pose_errors(result.transformation, T))
                    successes, stage_s, register_s = found[name]
                    successes.setdefault(scene, []).append(bool(registration_success(result.transformation, T)))
                    stage_s.append(stage)
                    register_s.append(total)
            for name in variants:
                successes, stage_s, register_s = found[name]
                per_scene = {s: float(np.mean(ok)) for s, ok in successes.items()}
                row = {"features": feat, "variant": name, "list": list_name, "recall": float(np.mean(list(per_scene.values()))),
                       "per_scene": per_scene, "pairs": sum(len(v) for v in successes.values()), "successes": successes,
                       "stage_median_s": float(np.median(stage_s)), "stage_mean_s": float(np.mean(stage_s)),
                       "register_median_s": float(np.median(register_s)), "register_mean_s": float(np.mean(register_s)),
                       "stage_s": stage_s, "register_s": register_s, "end_to_end": end_to_end, "load": os.getloadavg()[0]}
                ok = [s for scene_ok in successes.values() for s in scene_ok]
                right = np.array([e for e, s in zip(errors[name], ok) if s]).reshape(-1, 2)
                row.update(rre_median_deg=float(np.median(right[:, 0])) if len(right) else float("nan"),
                           rte_median_m=float(np.median(right[:, 1])) if len(right) else float("nan"))
                accepted = first[name]
                row.update(first_pass=int(sum(accepted)), false_accepts=int(sum(a and not s for a, s in zip(accepted, ok))))
                if name != variants[0]:
                    row["difference"], row["difference_se"] = paired_difference(successes, found[variants[0]][0])
                    reference = [s for scene_ok in found[variants[0]][0].values() for s in scene_ok]
                    # a wrong first-pass pose that costs recall: the first variant registered the pair
                    row["costly_false_accepts"] = int(sum(a and not s and r for a, s, r in zip(accepted, ok, reference)))
                    row["register_ratio_median"] = float(np.median(np.asarray(register_s) / np.asarray(found[variants[0]][2])))
                rows.append(row)
                log(format_row(row))
    return rows


def format_row(row: dict) -> str:
    scenes = " / ".join(f"{100 * r:.1f}" for r in row["per_scene"].values())
    diff = f"  {100 * row['difference']:+.1f} +- {100 * row['difference_se']:.1f}" if "difference" in row else ""
    ratio = f" (x{row['register_ratio_median']:.2f} a pair)" if "register_ratio_median" in row else ""
    first = f"  first pass {row['first_pass']}/{row['pairs']}, {row['false_accepts']} wrong" if row.get("first_pass") else ""
    costly = f" ({row['costly_false_accepts']} the first variant registered)" if first and "costly_false_accepts" in row else ""
    return (f"{row['features']:8s} {row['variant']:25s} {row['list']:9s} {100 * row['recall']:5.1f} % ({scenes}){diff}  "
            f"stage {row['stage_median_s']:.2f}/{row['stage_mean_s']:.2f} s  register {row['register_median_s']:.2f}/"
            f"{row['register_mean_s']:.2f} s{ratio}{first}{costly}  registered: median RRE {row['rre_median_deg']:.2f} deg, "
            f"RTE {100 * row['rte_median_m']:.1f} cm  load {row['load']:.1f}")


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    ap = argparse.ArgumentParser(prog=prog or "python -m graphite_bench.stage_recall", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    add_pair_options(ap, ["3DMatch", "3DLoMatch"])
    ap.set_defaults(pairs=50)
    ap.add_argument("--variants", nargs="+", default=["ransac", "consensus"], choices=list(VARIANTS),
                    help="estimator variants, the first the reference of the differences (default: ransac consensus)")
    ap.add_argument("--features", nargs="+", default=["graphite", "fpfh"], metavar="FEATURES",
                    help="graphite (the default model), fpfh, a bundled model's name or a weights file (default: graphite fpfh)")
    ap.add_argument("--cache", default="runs/stage_cache", help="descriptor cache folder (default runs/stage_cache)")
    ap.add_argument("--no-cache", action="store_true", help="describe afresh, store nothing")
    ap.add_argument("--end-to-end", action="store_true", help="run register itself on every pair (wall-clock times, no cache)")
    ap.add_argument("--seed", type=int, default=0, help="register's seed (default 0)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    for feat in args.features:
        if feat not in ("graphite", "fpfh") and feat not in list_models() and not Path(feat).is_file():
            ap.error(f"--features {feat!r} is neither graphite, fpfh, a bundled model ({', '.join(list_models())}) nor a weights file")
    scenes = scenes_of(args)
    print(f"scenes {', '.join(scenes)}; lists {', '.join(args.lists)}; {args.pairs} pairs each; load {os.getloadavg()[0]:.1f}")
    rows = run(Path(args.data), scenes, args.lists, args.pairs, args.variants, args.features,
               cache=None if args.no_cache else args.cache, end_to_end=args.end_to_end, seed=args.seed)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
