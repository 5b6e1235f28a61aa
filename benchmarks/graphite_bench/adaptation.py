"""Adaptation benchmarks: adapt throwaway copies of the default model to unlabelled scans, then score them with labels.

    graphite bench adapt --protocol own [--variants all=views,poses,distill views=views ...] [--minutes M]
    graphite bench adapt --protocol loso
    graphite bench adapt --protocol dragon
    graphite bench adapt --protocol eth [--eth-pairs 30]

Protocols (every adaptation sees only cloud files: no pose, no pair list):

- ``own`` (your own scans): for each 3DMatch validation scene, adapt on that scene's fragments
  alone, then score on its official 3DMatch and 3DLoMatch lists; mean over the scenes.
- ``loso`` (leave one scene out): for each scene, adapt on the other scenes' fragments together,
  then score on it.
- ``dragon``: adapt on the 15 dragon laser scans (2 mm voxel, no sensor position), then score on
  the dragon pairs.
- ``eth`` (another sensor, outdoors): for each ETH scene, adapt ``graphite-outdoor`` on that scene's
  32 laser scans alone (5 cm voxel, the sensor at each scan's origin), then score ``register``'s
  recall and the overlap's feature matching of :mod:`graphite_bench.eth` on a seeded subset of
  ``--eth-pairs`` pairs of its list, beside the starting model and FPFH at ``--eth-fpfh-voxels``.

Scores of ``own`` and ``loso``, beside the starting model and FPFH from the same run: feature-match recall (FMR), inlier
ratio (IR) and registration recall (RR, correspondence RANSAC on ``--ransac-pairs`` pairs) of the
3DMatch harness (:func:`graphite_bench.threedmatch.evaluate`: 5000 random keypoints, one radius,
the sensor at each fragment's origin), and ``register``'s own recall (its defaults: 1500 patches,
three radii, the consistency filter) on ``--register-pairs`` pairs spread over each list. The
adapted network is scored whatever its label-free check said (``keep_adapted``), and the check's
verdict is printed beside it, with its before/after figures, so the check can be judged against
the true figures; "as shipped" rows give what ``graphite adapt`` writes (the starting model when
the check refused). The pseudo-poses' precision against the ground truth is reported too.
The adapted models are written under ``OUT/models`` and never bundled.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from graphite_features.errors import InvalidArgumentError
from graphite_features.metrics import registration_success
from graphite_features.weights import load_weights, state_dict_checksum

from .realscan import machine_line, pct
from .seed_curve import DATA, spread_pairs
from .threedmatch import PAIR_LISTS, SCANS, VOXEL, evaluate, find_scenes, model_label, read_gt_log

PROTOCOLS = ("own", "loso", "dragon", "eth")
#: The variants run when ``--variants`` is not given: the SDK's default signals.
DEFAULT_VARIANTS = ("default",)
#: The starting model's row label (own, loso, dragon: the default model).
BASE = "graphite-scans"
#: The starting model of the ``eth`` protocol.
ETH_START = "graphite-outdoor"


def parse_variants(texts: Sequence[str] | None) -> dict[str, tuple[str, ...]]:
    """``["all=views,poses,distill", "views=views"]`` -> {name: signals}; ``default`` is the SDK's default signals."""
    from graphite_features.adapt import DEFAULT_SIGNALS, SIGNALS

    out = {}
    for text in texts or DEFAULT_VARIANTS:
        name, sep, signals = text.partition("=")
        chosen = DEFAULT_SIGNALS if not sep else tuple(s for s in signals.split(",") if s)
        if not name or name in out or name == BASE or set(chosen) - set(SIGNALS):
            raise InvalidArgumentError(f"--variants takes NAME=SIGNAL[,SIGNAL...] with signals from {SIGNALS}, got {text!r}")
        out[name] = tuple(chosen)
    return out


def fragment_files(data: Path, scene: str) -> list[Path]:
    """The scene's ``cloud_bin_N.npy`` files, in fragment order."""
    files = sorted((Path(data) / SCANS / scene).glob("cloud_bin_*.npy"), key=lambda p: int(p.stem.rsplit("_", 1)[1]))
    if not files:
        raise InvalidArgumentError(f"no cloud_bin_*.npy under {str(Path(data) / SCANS / scene)!r}")
    return files


def scene_poses(data: Path, scene: str, lists: Sequence[str] = PAIR_LISTS) -> Callable[[int, int], np.ndarray | None]:
    """``pose(i, j)``: the ground truth mapping fragment j into fragment i, chained through the pair lists (None when unlinked)."""
    edges: dict[int, list[tuple[int, np.ndarray]]] = {}
    for name in lists:
        for i, j, T in read_gt_log(Path(data) / SCANS / scene / name / "gt.log"):
            edges.setdefault(i, []).append((j, T))
            edges.setdefault(j, []).append((i, np.linalg.inv(T)))
    absolute: dict[int, np.ndarray] = {}
    for root in sorted(edges):
        if root in absolute:
            continue
        absolute[root], queue = np.eye(4), [root]
        while queue:
            a = queue.pop()
            for b, T in edges[a]:
                if b not in absolute:
                    absolute[b] = absolute[a] @ T
                    queue.append(b)

    def pose(i: int, j: int) -> np.ndarray | None:
        return None if i not in absolute or j not in absolute else np.linalg.inv(absolute[i]) @ absolute[j]
    return pose


def pose_precision(graph, truth: Callable[[int, int], np.ndarray | None]) -> dict:
    """Confirmed registrations of a pass and how many the ground truth calls right (RRE < 15 deg, RTE < 0.3 m)."""
    judged = [registration_success(graph.pose(i, j), truth(i, j)) for i, j in sorted(graph.confirmed) if truth(i, j) is not None]
    return {"confirmed": len(graph.confirmed), "judged": len(judged), "correct": int(sum(judged))}


def run_adaptation(files: Sequence[Path], output: Path, signals: tuple[str, ...], *, minutes: float | None, steps: int | None,
                   voxel: float, viewpoint, seed: int, reuse: bool, log: Callable[[str], None], pass_cache: bool = True,
                   weights: str | None = None) -> dict:
    """``adapt`` ``weights`` (None: the default model) to ``files`` (keeping the adapted network whatever the check says); the record beside the weights."""
    from graphite_features.adapt import adapt

    record_path = output.with_suffix(".json")
    if reuse and output.is_file() and record_path.is_file():
        log(f"  reusing {output}")
        return json.loads(record_path.read_text())
    t0, cpu0 = time.perf_counter(), time.process_time()
    changes = {k: v for k, v in (("minutes", minutes), ("steps", steps)) if v is not None}
    result = adapt([str(f) for f in files], output, weights=weights, voxel_size=voxel, viewpoint=viewpoint, signals=signals, seed=seed,
                   keep_adapted=True, progress=False, num_threads=1, command=f"graphite bench adapt ({len(files)} scans, {'+'.join(signals)})",
                   pass_cache=output.parents[1] / "passes" if pass_cache else None, **changes)
    record = {"signals": list(signals), "scans": len(files), "minutes": (time.perf_counter() - t0) / 60,
              "cpu_minutes": (time.process_time() - cpu0) / 60, "load": os.getloadavg()[0], "steps": result.steps,
              "improved": result.improved, "before": result.before.to_dict(), "after": result.after.to_dict(),
              "confirmed": result.confirmed, "training_pairs": result.training_pairs, "seconds": result.seconds,
              "graphs": {name: g.to_state() for name, g in result.registrations.items() if name in ("base", "final")}}
    record_path.write_text(json.dumps(record))
    log(f"  adapted {output.name}: {record['minutes']:.1f} min, {result.steps} steps, check {'improved' if result.improved else 'NOT improved'} "
        f"(IR {100 * result.before.inlier_ratio:.1f} -> {100 * result.after.inlier_ratio:.1f} %)")
    return record


def adapt_variants(args, variants: dict, files: Sequence[Path], folder: Path, *, voxel: float, viewpoint, log,
                   weights: str | None = None, truth: Callable[[int, int], np.ndarray | None] | None = None) -> tuple[dict, dict]:
    """:func:`run_adaptation` of each variant on ``files``, written as ``folder/NAME.pt``: ({name: path}, {name: record}),
    each record with its pseudo-poses' precision under ``truth`` when given."""
    paths, records = {}, {}
    folder.mkdir(parents=True, exist_ok=True)
    for name, signals in variants.items():
        paths[name] = folder / f"{name}.pt"
        records[name] = run_adaptation(files, paths[name], signals, minutes=args.minutes, steps=args.steps, voxel=voxel, viewpoint=viewpoint,
                                       seed=args.seed, reuse=args.reuse, log=log, pass_cache=not args.no_pass_cache, weights=weights)
        if truth is not None:
            records[name]["precision"] = {k: pose_precision(_graph(records[name], k), truth) for k in ("base", "final")}
    return paths, records


class RegisterRecall:
    """``register``'s own recall on spread pairs of a scene's lists, cached in ``folder/register_recall_SCENE.json`` by model checksum."""

    def __init__(self, folder: Path, data: Path, pairs: int) -> None:
        self.folder, self.data, self.pairs = Path(folder), data, pairs

    def recall(self, scene: str, features: str, log: Callable[[str], None]) -> dict[str, float]:
        """{list: recall} of ``register(..., features=features)`` (a weights file or "fpfh")."""
        import graphite_features as gf

        key = "fpfh" if features == "fpfh" else state_dict_checksum(load_weights(features)[0].state_dict())
        entry = f"{key}:{scene}:{self.pairs}"
        path = self.folder / f"register_recall_{scene}.json"
        cache = json.loads(path.read_text()) if path.is_file() else {}
        if entry not in cache:
            out = {}
            for name in PAIR_LISTS:
                ok = []
                for i, j, T in spread_pairs(read_gt_log(self.data / SCANS / scene / name / "gt.log"), self.pairs):
                    src = np.load(self.data / SCANS / scene / f"cloud_bin_{j}.npy").astype(np.float64)
                    tgt = np.load(self.data / SCANS / scene / f"cloud_bin_{i}.npy").astype(np.float64)
                    result = gf.register(src, tgt, voxel_size=VOXEL, features=features, viewpoint=(0.0, 0.0, 0.0), num_threads=1)
                    ok.append(bool(registration_success(result, T)))
                out[name] = float(np.mean(ok))
            cache[entry] = out
            path.write_text(json.dumps(cache, indent=1))
            log(f"  register recall {scene} {Path(features).stem}: " + ", ".join(f"{k} {100 * v:.1f}" for k, v in out.items()))
        return cache[entry]


def _scores(result: dict, scene: str, label: str) -> dict:
    per = result["conditions"]["given"]["scenes"][scene]
    return {name: {k: per[name][label].get(k) for k in ("fmr", "inlier_ratio", "rr", "pairs")} for name in PAIR_LISTS}


def score_3dmatch(data: Path, scene: str, models: dict[str, Path | None], *, out: Path, cache: Path, ransac_pairs: int | None,
                  workers: int, log) -> dict[str, dict]:
    """{label: {list: {fmr, inlier_ratio, rr, pairs}}} of each model on one scene (one radius, the sensor given)."""
    weights = [None if p is None else str(p) for p in models.values()]
    result = evaluate(weights=weights, data=data, methods=("graphite",), scenes=[scene], viewpoint=True, ransac_pairs=ransac_pairs or None,
                      register=bool(ransac_pairs), cache=str(cache), workers=workers, progress=False, log=log, out=None)
    labels = [f"graphite {BASE if p is None else Path(p).stem}" for p in weights]
    return {name: _scores(result, scene, label) for name, label in zip(models, labels)}


def score_fpfh(data: Path, scenes: Sequence[str], *, cache: Path, ransac_pairs: int | None, workers: int, fpfh_radii, log) -> dict:
    """{scene: {list: figures}} of FPFH at the radius the sweep chooses over ``scenes`` (the harness's rule), and that radius."""
    extra = {} if fpfh_radii is None else {"fpfh_radii": tuple(fpfh_radii)}
    result = evaluate(data=data, methods=("fpfh",), scenes=list(scenes), viewpoint=True, ransac_pairs=ransac_pairs or None,
                      register=bool(ransac_pairs), cache=str(cache), workers=workers, progress=False, log=log, out=None, **extra)
    return {"radius": result["fpfh_best_radius"], "scenes": {s: _scores(result, s, "fpfh") for s in scenes}}


def scene_scores(args, scene: str, models: dict[str, Path | None], recall: RegisterRecall | None, tag: str, log) -> dict:
    """:func:`score_3dmatch` and register's recall of ``models`` on ``scene``, kept in ``OUT/scores`` by the models'
    checksums, so a later run over more scenes (each scene run in its own process first) reads them."""
    out = Path(args.out) / "scores"
    out.mkdir(parents=True, exist_ok=True)
    key = {"models": {n: "base" if p is None else state_dict_checksum(load_weights(p)[0].state_dict()) for n, p in models.items()},
           "ransac_pairs": args.ransac_pairs, "register_pairs": args.register_pairs}
    path = out / f"{tag}_{scene}.json"
    if path.is_file():
        stored = json.loads(path.read_text())
        if stored["key"] == key:
            return stored["scores"]
    scores = score_3dmatch(Path(args.data), scene, models, out=Path(args.out), cache=Path(args.cache), ransac_pairs=args.ransac_pairs,
                           workers=args.workers, log=log)
    if recall is not None:
        for name, p in models.items():
            for lst, v in recall.recall(scene, "graphite-scans" if p is None else str(p), log).items():
                scores[name][lst]["register_rr"] = v
    path.write_text(json.dumps({"key": key, "scores": scores}, indent=1))
    return scores


def run_own(args, variants: dict, log) -> dict:
    """The your-own-scans protocol (see the module docstring); returns the per-scene rows."""
    data, out = Path(args.data), Path(args.out)
    scenes = args.scenes or find_scenes(data)
    recall = RegisterRecall(out, data, args.register_pairs) if args.register_pairs else None
    rows = {}
    for scene in scenes:
        log(f"{scene}: adapting {len(variants)} variant(s) on its {len(fragment_files(data, scene))} fragments")
        paths, records = adapt_variants(args, variants, fragment_files(data, scene), out / "models" / scene, voxel=VOXEL,
                                        viewpoint=(0.0, 0.0, 0.0), log=log, truth=scene_poses(data, scene))
        models = {BASE: None, **paths}
        rows[scene] = {"scores": scene_scores(args, scene, models, recall, "own", log), "records": records}
    return rows


def run_loso(args, variants: dict, log) -> dict:
    """The leave-one-scene-out protocol: adapt on the other scenes together, score on the one left out."""
    data, out = Path(args.data), Path(args.out)
    scenes = args.scenes or find_scenes(data)
    everything = find_scenes(data)
    recall = RegisterRecall(out, data, args.register_pairs) if args.register_pairs else None
    rows = {}
    for scene in scenes:
        others = [s for s in everything if s != scene]
        files = [f for s in others for f in fragment_files(data, s)]
        log(f"{scene}: adapting on {', '.join(others)} ({len(files)} fragments)")
        paths, records = adapt_variants(args, variants, files, out / "models" / f"without_{scene}", voxel=VOXEL,
                                        viewpoint=(0.0, 0.0, 0.0), log=log)
        models = {BASE: None, **paths}
        rows[scene] = {"scores": scene_scores(args, scene, models, recall, "loso", log), "records": records}
    return rows


def run_dragon(args, variants: dict, log) -> dict:
    """Adapt on the dragon scans (no sensor position), score on the dragon pairs."""
    from . import dragon

    data, out = Path(args.data), Path(args.out)
    files = sorted((data / dragon.FOLDER).glob("*.ply"), key=lambda p: int(p.stem.rsplit("_", 1)[1]))
    rows = {"scores": {}, "records": {}}
    base = dragon.evaluate(None, data, methods=("graphite", "fpfh"), cache=str(args.cache), workers=args.workers, progress=False, log=log)
    rows["scores"][BASE] = base["summary"]["dragon"]["graphite"]
    rows["scores"]["fpfh"] = base["summary"]["dragon"]["fpfh"]
    paths, rows["records"] = adapt_variants(args, variants, files, out / "models" / "dragon", voxel=dragon.VOXEL, viewpoint=None, log=log)
    for name, path in paths.items():
        result = dragon.evaluate(str(path), data, methods=("graphite",), cache=str(args.cache), workers=args.workers, progress=False, log=log)
        rows["scores"][name] = result["summary"]["dragon"]["graphite"]
    return rows


def run_eth(args, variants: dict, log) -> dict:
    """Adapt ``graphite-outdoor`` on each ETH scene's own scans, score it there with :func:`graphite_bench.eth.evaluate`."""
    from . import eth

    data, out = Path(args.data), Path(args.out)
    rows = {}
    for scene in args.scenes or eth.find_scenes(data):
        files = fragment_files(data, scene)
        log(f"{scene}: adapting {len(variants)} variant(s) of {ETH_START} on its {len(files)} scans")
        paths, records = adapt_variants(args, variants, files, out / "models" / scene, voxel=eth.VOXEL, viewpoint=eth.SENSOR, log=log,
                                        weights=ETH_START, truth=scene_poses(data, scene, (eth.PAIR_LIST,)))
        models = {ETH_START: ETH_START, **{name: str(p) for name, p in paths.items()}}
        result = eth.evaluate(weights=list(models.values()), data=data, scenes=[scene], max_pairs=args.eth_pairs, plain_pairs=0,
                              fpfh_radii_voxels=args.eth_fpfh_voxels, cache=args.cache, workers=args.workers,
                              progress=False, log=log)
        figures = result["scenes"][scene]
        scores = {name: figures[f"graphite {model_label(w)}"] for name, w in models.items()}
        scores.update({lab: figures[lab] for lab in figures if lab.startswith("fpfh")})
        rows[scene] = {"scores": scores, "records": records}
    return rows


def eth_table(rows: dict) -> str:
    """Markdown: per ETH scene and method, register's recall, the overlap's FMR / IR, seconds a pair, and the adaptation."""
    lines = ["| scene | method | pairs | RR | RR strict | FMR | IR | s / pair | adapt min (CPU min, steps) | check IR before -> after (verdict) | "
             "pseudo-poses correct / judged (base -> final) |", "|" + "---|" * 11]
    for scene, row in rows.items():
        for name, s in row["scores"].items():
            rec = row["records"].get(name)
            extra = "— | — | —" if rec is None else _record_cells(rec)
            lines.append(f"| {scene.removeprefix('eth_')} | {name} | {s['pairs']} | {pct(s['rr'])} | {pct(s['rr_strict'])} | "
                         f"{pct(s.get('fmr'))} | {pct(s.get('inlier_ratio'))} | {s['median_s']:.1f} | {extra} |")
    names = list(next(iter(rows.values()))["scores"])
    if len(rows) > 1:
        for name in names:
            per = [row["scores"][name] for row in rows.values()]
            minutes = [row["records"][name]["minutes"] for row in rows.values() if name in row["records"]]
            lines.append(f"| mean | {name} | {sum(p['pairs'] for p in per)} | {pct(np.mean([p['rr'] for p in per]))} | "
                         f"{pct(np.mean([p['rr_strict'] for p in per]))} | {pct(np.mean([p['fmr'] for p in per]))} | "
                         f"{pct(np.mean([p['inlier_ratio'] for p in per]))} | {np.mean([p['median_s'] for p in per]):.1f} | "
                         + (f"{np.mean(minutes):.1f} | — | — |" if minutes else "— | — | — |"))
    return "\n".join(lines)


def _record_cells(rec: dict) -> str:
    """The adaptation's minutes, check and pseudo-pose precision, as three table cells."""
    b, a = rec["before"], rec["after"]
    p = rec.get("precision")
    prec = "—" if p is None else f"{p['base']['correct']}/{p['base']['judged']} -> {p['final']['correct']}/{p['final']['judged']}"
    return (f"{rec['minutes']:.1f} ({rec.get('cpu_minutes', 0):.1f} CPU, {rec['steps']} steps) | "
            f"{100 * b['inlier_ratio']:.1f} -> {100 * a['inlier_ratio']:.1f} ({'kept' if rec['improved'] else 'refused'}) | {prec}")


def _graph(record: dict, name: str):
    from graphite_features.adapt.pseudo import PoseGraph

    return PoseGraph.from_state(record["graphs"][name])


def _cell(s: dict, key: str) -> str:
    return pct(s.get(key))


def scene_table(rows: dict, fpfh: dict | None) -> str:
    """Markdown: per scene and method, FMR / IR / RR (harness) and register's recall on both lists, with the adaptation's minutes and check."""
    head = ("| scene | method | 3DMatch FMR | IR | RR | register RR | 3DLoMatch FMR | IR | RR | register RR | adapt min (CPU min, steps) | "
            "check IR before -> after (verdict) | pseudo-poses correct / judged (base -> final) |")
    lines = [head, "|" + "---|" * 13]
    for scene, row in rows.items():
        methods = dict(row["scores"])
        if fpfh is not None:
            methods = {f"FPFH {fpfh['radius']:g} m": fpfh["scenes"][scene], **methods}
        for name, s in methods.items():
            rec = row["records"].get(name)
            cells = [f"{_cell(s[lst], 'fmr')} | {_cell(s[lst], 'inlier_ratio')} | {_cell(s[lst], 'rr')} | {_cell(s[lst], 'register_rr')}"
                     for lst in PAIR_LISTS]
            extra = "— | — | —" if rec is None else _record_cells(rec)
            lines.append(f"| {scene.removeprefix('3dmatch_')} | {name} | " + " | ".join(cells) + f" | {extra} |")
    return "\n".join(lines)


def mean_table(rows: dict, fpfh: dict | None) -> str:
    """Markdown: the means over the scenes, adapted rows as scored and as shipped (the starting model where the check refused)."""
    scenes = list(rows)
    names = list(next(iter(rows.values()))["scores"])
    series: dict[str, list[dict]] = {}
    if fpfh is not None:
        series[f"FPFH {fpfh['radius']:g} m"] = [fpfh["scenes"][s] for s in scenes]
    for name in names:
        series[name] = [rows[s]["scores"][name] for s in scenes]
        if name != BASE and "records" in rows[scenes[0]]:
            series[f"{name}, as shipped"] = [rows[s]["scores"][name if rows[s]["records"][name]["improved"] else BASE] for s in scenes]
    keys = ("fmr", "inlier_ratio", "rr", "register_rr")
    lines = ["| method | 3DMatch FMR | IR | RR | register RR | 3DLoMatch FMR | IR | RR | register RR | adapt min (max) |", "|" + "---|" * 10]
    for name, per in series.items():
        cells = []
        for lst in PAIR_LISTS:
            for k in keys:
                vals = [p[lst].get(k) for p in per]
                cells.append("—" if any(v is None for v in vals) else pct(float(np.mean(vals))))
        base_name = name.split(",")[0]
        minutes = [rows[s]["records"][base_name]["minutes"] for s in scenes if base_name in rows[s].get("records", {})]
        cells.append(f"{np.mean(minutes):.1f} ({max(minutes):.1f})" if minutes else "—")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def dragon_table(rows: dict) -> str:
    lines = ["| method | FMR | IR | RR | adapt min | check IR before -> after (verdict) |", "|---|---|---|---|---|---|"]
    for name, s in rows["scores"].items():
        rec = rows["records"].get(name)
        extra = "— | —" if rec is None else (f"{rec['minutes']:.1f} | {100 * rec['before']['inlier_ratio']:.1f} -> "
                                             f"{100 * rec['after']['inlier_ratio']:.1f} ({'kept' if rec['improved'] else 'refused'})")
        lines.append(f"| {name} | {pct(s['fmr'])} | {pct(s['inlier_ratio'])} | {pct(s.get('rr'))} | {extra} |")
    return "\n".join(lines)


def build_parser(prog: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", default=str(DATA))
    p.add_argument("--protocol", choices=PROTOCOLS, default="own")
    p.add_argument("--variants", nargs="+", default=None, metavar="NAME=SIGNALS",
                   help="adaptations to compare, e.g. views=views all=views,poses,distill (default: the SDK's default signals)")
    p.add_argument("--minutes", type=float, default=None, help="each adaptation's wall-clock budget (default: the SDK's)")
    p.add_argument("--steps", type=int, default=None, help="each adaptation's steps (default: the SDK's; fewer if the budget runs out)")
    p.add_argument("--scenes", nargs="+", default=None, help="3DMatch scene folders (default: every 3dmatch_* scene)")
    p.add_argument("--ransac-pairs", type=int, default=50, help="harness RANSAC pairs per list and scene (0: skip the harness's RANSAC; default 50)")
    p.add_argument("--register-pairs", type=int, default=12, help="register's own recall: pairs per list and scene (0: skip; default 12)")
    p.add_argument("--eth-pairs", type=int, default=30, help="eth: pairs per scene, a seeded subset of its list (default 30)")
    p.add_argument("--eth-fpfh-voxels", type=float, nargs="+", default=[12.0],
                   help="eth: FPFH radii in voxels (default 12, the best of the ETH benchmark's sweep; --no-fpfh does not apply)")
    p.add_argument("--fpfh-radii", type=float, nargs="+", default=None, help="FPFH radii swept (default: the harness's)")
    p.add_argument("--no-fpfh", action="store_true", help="skip the FPFH rows")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-pass-cache", action="store_true",
                   help="compute the starting model's registration pass in every adaptation (as graphite adapt does) instead of "
                        "sharing it between variants on the same scans; the adaptation's minutes then time what a user waits")
    p.add_argument("--reuse", action="store_true", help="reuse adapted models (and their records) already in OUT/models")
    p.add_argument("--out", default="bench_results/adapt")
    p.add_argument("--cache", default=None, help="descriptor cache (default OUT/cache)")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("-q", "--quiet", action="store_true")
    return p


def main(argv: list[str] | None = None, prog: str = "python -m graphite_bench.adaptation") -> int:
    args = build_parser(prog).parse_args(argv)
    variants = parse_variants(args.variants)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    args.cache = args.cache or str(out / "cache")
    log = (lambda m: None) if args.quiet else (lambda m: print(m, file=sys.stderr, flush=True))
    t0 = time.perf_counter()
    log(f"adaptation benchmark, protocol {args.protocol}, variants {variants}; {machine_line()}")
    if args.protocol == "dragon":
        rows = run_dragon(args, variants, log)
        text = dragon_table(rows)
    elif args.protocol == "eth":
        rows = run_eth(args, variants, log)
        text = eth_table(rows) + "\n"
    else:
        rows = run_own(args, variants, log) if args.protocol == "own" else run_loso(args, variants, log)
        fpfh = None if args.no_fpfh else score_fpfh(Path(args.data), list(rows), cache=Path(args.cache), ransac_pairs=args.ransac_pairs,
                                                   workers=args.workers, fpfh_radii=args.fpfh_radii, log=log)
        if fpfh is not None and args.register_pairs:
            recall = RegisterRecall(out, Path(args.data), args.register_pairs)
            for scene in rows:
                for lst, v in recall.recall(scene, "fpfh", log).items():
                    fpfh["scenes"][scene][lst]["register_rr"] = v
        text = (f"### Mean over {len(rows)} scenes\n\n{mean_table(rows, fpfh)}\n\n### Per scene\n\n{scene_table(rows, fpfh)}\n")
        rows = {"scenes": rows, "fpfh": fpfh}
    shown = ", ".join(f"{k} ({'+'.join(v)})" for k, v in variants.items())
    text = (f"Adaptation benchmark, protocol `{args.protocol}`, variants {shown}, "
            f"steps {args.steps or 'default'}, budget {args.minutes or 'default'} min; {machine_line()}; "
            f"wall {(time.perf_counter() - t0) / 60:.0f} min. Figures in %.\n\n" + text)
    (out / f"adapt_{args.protocol}.md").write_text(text)
    (out / f"adapt_{args.protocol}.json").write_text(json.dumps(rows, indent=1, default=str))
    print(text)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
