"""The 3DMatch / 3DLoMatch benchmark over the 3DMatch test scenes under ``scans/`` (validation only).

Protocol, per scene: the scene's fragments at 2.5 cm (``cloud_bin_N.npy``), the official pair lists
``3DMatch/gt.log`` (overlap > 30 %) and ``3DLoMatch/gt.log`` (10-30 %). In ``gt.log`` a record
``i j n`` and a 4x4 matrix maps fragment j into fragment i's frame, so fragment j is the source
and fragment i the target. Each fragment gets 5000 random keypoints drawn with
``numpy.random.default_rng((KEYPOINT_SEED, N))`` (N the fragment number), the same for every
method; descriptors are computed at those keypoints on the whole fragment; each source keypoint is
matched to its nearest target descriptor (plain) and the mutual subset is kept as well; a match is
an inlier when the ground truth brings it within tau1 = 0.1 m; feature-match recall is the share of
pairs with an inlier ratio >= tau2 = 0.05; registration recall is the share of pairs that Open3D
correspondence RANSAC on the same keypoints and plain matches registers with RRE < 15 deg and
RTE < 0.3 m (on every pair, or on a seeded subset of ``ransac_pairs`` pairs per list and scene).

Every figure is reported per scene and as the mean over the scenes (the paper's convention). FPFH's
radius is swept and the radius with the highest mean 3DMatch FMR is reported beside Graphite (one
radius for every scene). Each sensor condition is a separate pass over the same keypoints: "given"
tells both methods the sensor is at each fragment's origin (each fragment is in its first camera's
frame; Graphite's frames and FPFH's normals face it), "not given" tells neither.

``evaluate`` is the Python entry point (used by the training experiments to score weights files).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from graphite_features.bundled import DEFAULT_MODEL
from graphite_features.errors import InvalidArgumentError, check_radius_scales
from graphite_features.extractor import GraphiteExtractor

from .descriptors import DescriptorCache, FpfhMethod, GraphiteMethod
from .pair_protocol import RansacSettings, Thresholds, summarize
from .realscan import Pair, draw_keypoints, machine_line, pct, run_benchmark, summary_table, write_outputs

#: Folder of the scan data sets inside the data folder; 3DMatch scenes are its ``3dmatch_*`` folders with pair lists.
SCANS = Path("scans")
SCENE_PREFIX = "3dmatch_"
#: The redkitchen fragments (the one scene of ``quick`` runs and of the frame diagnostic).
SCENE = SCANS / "3dmatch_redkitchen"
#: Pair lists, in the order they are reported; the first chooses FPFH's radius.
PAIR_LISTS = ("3DMatch", "3DLoMatch")
#: Seed of the keypoint draw (combined with the fragment number).
KEYPOINT_SEED = 0
NUM_KEYPOINTS = 5000
VOXEL = 0.025
#: FPFH radii swept (metres). max_nn 500: a flat 0.3 m disc at 2.5 cm holds about 450 points, so the radius, not
#: the cap, bounds the search (at the tutorial's 100 every radius above about 0.14 m gives the same FPFH).
#: Normals within 2 voxels, 30 neighbours at most (as the SDK's register). Every earlier sweep over
#: 0.10-0.30 m (redkitchen, with and without the sensor) rose with the radius up to 0.30 m, 0.10-0.20 m
#: trailing by 9-47 points; the sweep goes past it to 0.35 m, and each radius costs about 4.5 s a fragment.
FPFH_RADII = (0.25, 0.30, 0.35)
FPFH_MAX_NN = 500
#: Fragments of ``--quick``: 5 3DMatch pairs and 1 3DLoMatch pair among them.
QUICK_FRAGMENTS = (0, 1, 2, 5)
METHODS = ("graphite", "fpfh")
#: Seed of the pair subset drawn by ``max_pairs``; ``PAIR_SEED + 1`` draws the RANSAC subset.
PAIR_SEED = 0
#: Sensor conditions: name -> whether both methods are told the sensor is at each fragment's origin.
SENSORS = {"given": True, "not given": False}


def find_scenes(data: str | os.PathLike) -> list[str]:
    """Names of the 3DMatch scene folders under ``data/scans`` (``3dmatch_*`` with both pair lists), sorted."""
    root = Path(data) / SCANS
    if not root.is_dir():
        return []
    return sorted(d.name for d in root.iterdir()
                  if d.name.startswith(SCENE_PREFIX) and all((d / name / "gt.log").is_file() for name in PAIR_LISTS))


def read_gt_log(path: str | Path) -> list[tuple[int, int, np.ndarray]]:
    """Parse a 3DMatch ``gt.log``: records ``(i, j, T)`` where T (4, 4) maps fragment j into fragment i.

    Raises:
        InvalidArgumentError: a missing file or a malformed record.
    """
    path = Path(path)
    if not path.is_file():
        raise InvalidArgumentError(f"pair list {str(path)!r} does not exist")
    lines = [ln.split() for ln in path.read_text().splitlines() if ln.strip()]
    if len(lines) % 5:
        raise InvalidArgumentError(f"{path}: {len(lines)} non-empty lines; gt.log records take 5 lines each")
    records = []
    for k in range(0, len(lines), 5):
        head = lines[k]
        try:
            T = np.array([[float(v) for v in row] for row in lines[k + 1:k + 5]])
            i, j = int(head[0]), int(head[1])
        except (ValueError, IndexError) as exc:
            raise InvalidArgumentError(f"{path}: malformed record at line {k + 1}: {exc}") from exc
        if T.shape != (4, 4) or len(head) < 2:
            raise InvalidArgumentError(f"{path}: record at line {k + 1} is not 'i j n' and a 4x4 matrix")
        records.append((i, j, T))
    return records


def read_overlaps(path: str | Path) -> dict[tuple[int, int], float]:
    """``gt_overlap.log`` lines ``i,j,overlap`` as {(i, j): overlap}; {} when the file is absent."""
    path = Path(path)
    if not path.is_file():
        return {}
    out = {}
    for ln in path.read_text().splitlines():
        parts = ln.replace(",", " ").split()
        if len(parts) >= 3:
            out[int(parts[0]), int(parts[1])] = float(parts[2])
    return out


def load_pairs(scene: Path, list_name: str, fragments: Sequence[int] | None = None, max_pairs: int | None = None) -> list[Pair]:
    """Pairs of ``scene/list_name/gt.log`` (source = fragment j, target = fragment i), optionally
    only those whose two fragments are in ``fragments``, and at most ``max_pairs`` of them (a
    random subset drawn with ``default_rng(PAIR_SEED)``, kept in file order)."""
    overlaps = read_overlaps(scene / list_name / "gt_overlap.log")
    keep = None if fragments is None else set(fragments)
    pairs = [Pair(f"{i}_{j}", f"cloud_bin_{j}", f"cloud_bin_{i}", T, overlaps.get((i, j)))
             for i, j, T in read_gt_log(scene / list_name / "gt.log") if keep is None or {i, j} <= keep]
    if max_pairs is not None and len(pairs) > max_pairs:
        chosen = np.sort(np.random.default_rng(PAIR_SEED).choice(len(pairs), max_pairs, replace=False))
        pairs = [pairs[k] for k in chosen]
    return pairs


def scene_pairs(root: Path, scene: str, list_name: str, fragments: Sequence[int] | None = None,
                max_pairs: int | None = None) -> list[Pair]:
    """:func:`load_pairs` of ``root/scene`` with the scene in each pair's name and cloud ids
    (``"scene:i_j"``, ``"scene/cloud_bin_j"``) and as its ``group``."""
    return [Pair(f"{scene}:{p.name}", f"{scene}/{p.source}", f"{scene}/{p.target}", p.T_gt, p.overlap, group=scene)
            for p in load_pairs(root / scene, list_name, fragments, max_pairs)]


def model_label(weights) -> str:
    """How a model is named in the tables: its bundled name (None: the default model's) or a file's stem."""
    if weights is None:
        return DEFAULT_MODEL
    if isinstance(weights, str) and not weights.endswith(".pt"):
        return weights
    return Path(weights).stem


def evaluate(weights=None, data: str | os.PathLike = "../shared/data", out: str | os.PathLike | None = None,
             methods: Sequence[str] = METHODS, quick: bool = False, *, scenes: Sequence[str] | None = None,
             patch_radius: float | None = None, fpfh_radii: Sequence[float] = FPFH_RADII, fpfh_max_nn: int = FPFH_MAX_NN,
             num_keypoints: int = NUM_KEYPOINTS, keypoint_seed: int = KEYPOINT_SEED,
             max_pairs: int | None = None, ransac_pairs: int | None = None, viewpoint: bool | str = False, register: bool = True,
             cache: str | os.PathLike | None = "default", workers: int = 2, progress: bool = True,
             log: Callable[[str], None] = print, radius_scales: Sequence[Sequence[float]] | None = None,
             ransac_mutual: bool = False) -> dict:
    """Score Graphite models and the FPFH radius sweep on the 3DMatch / 3DLoMatch lists of the scenes found.

    Args:
        weights: a model name or weights file, None for the default model, or a list of them (each is a
            Graphite method of its own, labelled by :func:`model_label`; one model is labelled "graphite").
        data: the shared data folder (holding ``scans/3dmatch_*``).
        out: folder for ``3dmatch_pairs.csv``, ``3dmatch.json`` and ``3dmatch.md``; None writes nothing.
        methods: any of "graphite", "fpfh".
        quick: redkitchen fragments 0, 1, 2 and 5 only (5 + 1 pairs), for CI.
        scenes: scene folder names under ``data/scans`` (default: every one :func:`find_scenes` finds).
        patch_radius: Graphite patch radius in metres (None: each model's own, at the 2.5 cm voxel).
        fpfh_radii: FPFH radii in metres; the highest mean 3DMatch FMR over the scenes is reported as "fpfh".
        fpfh_max_nn: FPFH neighbour cap (500: the radius bounds the search).
        num_keypoints, keypoint_seed: the keypoint draw (5000, seed 0 by default).
        max_pairs: score at most this many pairs per list and scene (a seeded random subset; None: all).
        ransac_pairs: run RANSAC on at most this many of them per list and scene (another seeded subset;
            None: every scored pair); FMR and inlier ratios always use every scored pair.
        viewpoint: True (the sensor given), False (not given) or "both" (two passes, given first).
        register: run RANSAC for registration recall (False: FMR and inlier ratios only).
        cache: descriptor cache folder; "default" is ``<out>/cache`` (or no cache without ``out``), None disables it.
        workers: processes for matching and RANSAC.
        progress: tqdm bars on stderr; log: where progress lines go.
        radius_scales: one ``GraphiteExtractor.radius_scales`` per model (None: one radius each); a
            model with several radii is labelled with them, so a model can run beside itself.
        ransac_mutual: also run RANSAC on the mutual matches, as ``register`` matches (``rr_mutual``
            beside ``rr``, on the same pairs).

    Returns:
        dict with ``conditions`` (sensor condition -> {``scenes``: scene -> list -> method -> figures,
        ``mean``: list -> method -> figures averaged over the scenes, ``sweep``: FPFH radius -> mean and
        per-scene 3DMatch figures, ``fpfh_best_radius``, ``records``, ``describe_seconds``, ``seconds``}),
        ``summary`` / ``sweep`` / ``fpfh_best_radius`` of the first condition (its means), ``machine``,
        ``settings`` and ``wall_s``. Figures: ``fmr``, ``fmr_mutual``, ``inlier_ratio``,
        ``inlier_ratio_mutual``, ``rr`` (when registered), ``pairs``; means add ``fmr_se`` / ``rr_se``.

    Raises:
        InvalidArgumentError: unknown methods or scenes, missing data, bad counts.
    """
    t0 = time.perf_counter()
    unknown = set(methods) - set(METHODS)
    if unknown or not methods:
        raise InvalidArgumentError(f"methods must be a non-empty subset of {METHODS}, got {list(methods)}")
    if num_keypoints < 3 or workers < 1:
        raise InvalidArgumentError(f"num_keypoints must be >= 3 and workers >= 1, got {num_keypoints} and {workers}")
    for name, v in (("max_pairs", max_pairs), ("ransac_pairs", ransac_pairs)):
        if v is not None and v < 1:
            raise InvalidArgumentError(f"{name} must be >= 1, got {v}")
    if viewpoint not in (True, False, "both"):
        raise InvalidArgumentError(f"viewpoint must be True, False or 'both', got {viewpoint!r}")
    found = find_scenes(data)
    if quick:
        scenes = [SCENE.name]
    elif scenes is None:
        scenes = found
    missing = [s for s in scenes if s not in found]
    if missing or not scenes:
        raise InvalidArgumentError(f"no 3DMatch scene folder {missing or ''} under {str(Path(data) / SCANS)!r} "
                                   f"(found: {found or 'none'}): pass the shared data folder as data")
    fragments = QUICK_FRAGMENTS if quick else None
    models = list(weights) if isinstance(weights, (list, tuple)) else [weights]
    scales = [(1.0,)] * len(models) if radius_scales is None else [check_radius_scales("radius_scales", r) for r in radius_scales]
    if len(scales) != len(models):
        raise InvalidArgumentError(f"radius_scales needs one entry per model: {len(scales)} for {len(models)} models")
    labels = ["graphite"] if len(models) == 1 else [f"graphite {model_label(w)}" for w in models]
    labels = [label if r == (1.0,) else f"{label} radii {'+'.join(f'{x:g}' for x in r)}" for label, r in zip(labels, scales)]
    if len(set(labels)) != len(labels):
        raise InvalidArgumentError(f"two models share a label: {labels}")

    clouds, keypoints, pair_lists = {}, {}, {name: [] for name in PAIR_LISTS}
    ransac_subset: set[str] | None = None if ransac_pairs is None else set()
    for scene in scenes:
        folder = Path(data) / SCANS / scene
        for name in PAIR_LISTS:
            pairs = scene_pairs(Path(data) / SCANS, scene, name, fragments, max_pairs)
            pair_lists[name] += pairs
            if ransac_subset is not None:
                k = min(ransac_pairs, len(pairs))
                chosen = np.random.default_rng(PAIR_SEED + 1).choice(len(pairs), k, replace=False) if k else []
                ransac_subset.update(pairs[c].name for c in chosen)
        ids = sorted({c.split("/", 1)[1] for pairs in pair_lists.values() for p in pairs if p.group == scene
                      for c in (p.source, p.target)})
        for c in ids:
            clouds[f"{scene}/{c}"] = np.load(folder / f"{c}.npy").astype(np.float64)
            keypoints[f"{scene}/{c}"] = draw_keypoints(len(clouds[f"{scene}/{c}"]), num_keypoints, keypoint_seed, int(c.rsplit("_", 1)[1]))

    th, ransac = Thresholds(), RansacSettings(mutual=ransac_mutual)
    cache_dir = (None if out is None else Path(out) / "cache") if cache == "default" else cache
    sensors = ["given", "not given"] if viewpoint == "both" else ["given" if viewpoint else "not given"]
    conditions, radii = {}, {}
    for condition in sensors:
        sensor = (0.0, 0.0, 0.0) if SENSORS[condition] else None
        chosen = []
        if "graphite" in methods:
            for w, label, r in zip(models, labels, scales):
                options = {"voxel_size": VOXEL} if patch_radius is None else {"patch_radius": patch_radius}
                ext = GraphiteExtractor(weights=w, viewpoint=sensor, radius_scales=r, **options)
                radii[label] = ext.patch_radius
                chosen.append(GraphiteMethod(ext, label))
        if "fpfh" in methods:
            chosen += [FpfhMethod(radius=float(r), normal_radius=2 * VOXEL, max_nn=fpfh_max_nn, viewpoint=sensor) for r in fpfh_radii]
        log(f"3DMatch, sensor {condition}: {len(scenes)} scenes ({', '.join(scenes)}), {len(clouds)} fragments, "
            f"{', '.join(f'{n} {len(p)} pairs' for n, p in pair_lists.items())}"
            f"{'' if ransac_subset is None else f' (RANSAC on {len(ransac_subset)})'}, {num_keypoints} keypoints (seed {keypoint_seed}); "
            f"{machine_line()}")
        r = run_benchmark(clouds, keypoints, pair_lists, chosen, th, ransac, cache=DescriptorCache(cache_dir), workers=workers,
                          register=register, show_progress=progress, log=log, ransac_pairs=ransac_subset,
                          choose=lambda rows: _scene_mean_key(rows, th))
        conditions[condition] = _by_scene(r, scenes, th)
    first = conditions[sensors[0]]
    settings = {"data": str(Path(data) / SCANS), "scenes": list(scenes), "quick": quick, "max_pairs": max_pairs,
                "ransac_pairs": ransac_pairs, "fragments": len(clouds), "num_keypoints": num_keypoints, "keypoint_seed": keypoint_seed,
                "weights": [model_label(w) for w in models], "radius_scales": [list(r) for r in scales], "patch_radius": radii,
                "sensors": sensors, "register": register,
                "fpfh_radii": list(fpfh_radii), "fpfh_max_nn": fpfh_max_nn, "normal_radius": 2 * VOXEL, "thresholds": th, "ransac": ransac}
    result = {"conditions": conditions, "summary": first["mean"], "sweep": first["sweep"], "fpfh_best_radius": first["fpfh_best_radius"],
              "records": [{**row, "sensor": c} for c, v in conditions.items() for row in v.pop("records")], "settings": settings,
              "machine": machine_line(), "wall_s": time.perf_counter() - t0}
    if out is not None:
        write_outputs(Path(out), "3dmatch", result, markdown(result), settings)
    return result


def _scene_mean_key(rows: list[dict], th: Thresholds) -> tuple[float, float]:
    """FPFH's radius choice: mean 3DMatch FMR over the scenes, ties to the mean inlier ratio."""
    per = [summarize([r for r in rows if r["group"] == g], th) for g in sorted({r["group"] for r in rows})]
    return float(np.mean([s["fmr"] for s in per])), float(np.mean([s["inlier_ratio"] for s in per]))


def scene_mean(per_scene: Sequence[dict], extra: Sequence[str] = ()) -> dict:
    """Mean of per-scene figures, with the standard error of the FMR and RR means (binomial per scene).

    A figure (the feature-matching ones and ``extra`` keys) is averaged where every scene has it.
    """
    out = {"pairs": int(sum(s["pairs"] for s in per_scene)), "scenes": len(per_scene)}
    for key in ("fmr", "fmr_mutual", "inlier_ratio", "inlier_ratio_mutual", "matches_mutual", *extra):
        if all(s.get(key) is not None for s in per_scene):
            out[key] = float(np.mean([s[key] for s in per_scene]))
    if "fmr" in out:
        out["fmr_se"] = _binomial_se_of_mean(per_scene, "fmr", "pairs")
    if all("rr" in s for s in per_scene):
        out["rr"] = float(np.mean([s["rr"] for s in per_scene]))
        out["rr_pairs"] = int(sum(s["rr_pairs"] for s in per_scene))
        out["rr_se"] = _binomial_se_of_mean(per_scene, "rr", "rr_pairs")
    if all("rr_mutual" in s for s in per_scene):
        out["rr_mutual"] = float(np.mean([s["rr_mutual"] for s in per_scene]))
        out["rr_mutual_se"] = _binomial_se_of_mean(per_scene, "rr_mutual", "rr_pairs")
    return out


def _binomial_se_of_mean(per_scene: Sequence[dict], rate: str, count: str) -> float:
    """Standard error of the mean over scenes of ``rate``, each scene's a binomial share of its ``count`` pairs."""
    return float(np.sqrt(sum(s[rate] * (1 - s[rate]) / s[count] for s in per_scene)) / len(per_scene))


def _by_scene(r: dict, scenes: Sequence[str], th: Thresholds) -> dict:
    """Per-scene summaries, their means and the per-scene FPFH sweep from one :func:`run_benchmark` result."""
    records = r["records"]
    shown = {label: s["method"] for label, s in r["summary"][PAIR_LISTS[0]].items()}
    per = {scene: {name: {label: {**summarize([x for x in records if x["benchmark"] == name and x["group"] == scene
                                               and x["method"] == method], th), "method": method}
                          for label, method in shown.items()} for name in PAIR_LISTS} for scene in scenes}
    mean = {name: {label: {**scene_mean([per[sc][name][label] for sc in scenes]), "method": method}
                   for label, method in shown.items()} for name in PAIR_LISTS}
    sweep = {}
    for fp in r["sweep"][PAIR_LISTS[0]]:
        rows = [x for x in records if x["benchmark"] == PAIR_LISTS[0] and x["method"] == fp]
        by = {sc: summarize([x for x in rows if x["group"] == sc], th) for sc in scenes}
        sweep[fp] = {"mean": scene_mean(list(by.values())), **by}
    return {"scenes": per, "mean": mean, "sweep": sweep, "fpfh_best_radius": r["fpfh_best_radius"], "records": records,
            "describe_seconds": r["describe_seconds"], "seconds": r["seconds"]}


def markdown(result: dict) -> str:
    """Per sensor condition: the mean table, the per-scene tables and the FPFH sweep, with their settings."""
    s = result["settings"]
    th, rs = s["thresholds"], s["ransac"]
    radius = ", ".join(f"{k} {v:g} m" for k, v in s["patch_radius"].items()) or "—"
    subset = f", at most {s['max_pairs']} random pairs per list and scene (seed {PAIR_SEED})" if s.get("max_pairs") else ""
    rsub = (f"; RANSAC on at most {s['ransac_pairs']} random pairs per list and scene (seed {PAIR_SEED + 1})"
            if s.get("ransac_pairs") else "")
    text = (f"3DMatch test scenes at 2.5 cm ({', '.join(s['scenes'])}: {s['fragments']} fragments{', quick subset' if s['quick'] else ''}"
            f"{subset}{rsub}), {s['num_keypoints']} random keypoints per fragment (seed {s['keypoint_seed']}), Graphite models: "
            f"{', '.join(s['weights'])} (patch radius {radius}); FPFH max_nn {s['fpfh_max_nn']}, normals radius {s['normal_radius']:g} m / "
            f"30 neighbours, radius swept over {', '.join(f'{r:g}' for r in s['fpfh_radii'])} m and chosen by the mean 3DMatch FMR. "
            f"Inlier: tau1 = {th.tau1:g} m; FMR: inlier ratio >= tau2 = {th.tau2:g}; "
            f"RR: Open3D correspondence RANSAC on the plain matches (distance {th.ransac_distance:g} m, ransac_n {rs.ransac_n}, "
            f"edge length {rs.edge_length:g}, {rs.max_iteration} iterations, confidence {rs.confidence:g}, seed {rs.seed}), "
            f"success when RRE < {th.rre_deg:g} deg and RTE < {th.rte:g} m"
            f"{'; RR mutual: the same RANSAC on the mutual matches, as register matches' if rs.mutual else ''}. "
            f"Means are over the scenes; +- is one standard error. "
            f"Wall time {result['wall_s']:.0f} s ({result['machine']}).\n")
    for condition, c in result["conditions"].items():
        text += f"\n### Sensor {condition}: mean over {len(c['scenes'])} scenes\n\n" + mean_table(c["mean"]) + "\n"
        for scene, summary in c["scenes"].items():
            text += f"\n{scene}, sensor {condition}:\n\n" + summary_table({"summary": summary}) + "\n"
        text += f"\nFPFH radius sweep, sensor {condition} (3DMatch, no RANSAC; mean over the scenes, then each scene):\n\n"
        text += _sweep_table(c) + "\n"
    return text


def mean_table(mean: dict) -> str:
    """Markdown: one row per pair list and method of the means over scenes (an "RR mutual" column
    where RANSAC also ran on the mutual matches)."""
    mutual = any("rr_mutual" in m for methods in mean.values() for m in methods.values())
    lines = ["| benchmark | method | pairs | FMR % | FMR mutual % | IR % | IR mutual % | RR % (pairs) |" + (" RR mutual % |" if mutual else ""),
             "|---|---|---|---|---|---|---|---|" + ("---|" if mutual else "")]
    for name, methods in mean.items():
        for label, m in methods.items():
            shown = label if label != "fpfh" else f"FPFH (best: {m['method'].split('=')[1]})"
            rr = "—" if "rr" not in m else f"{pct(m['rr'])} +- {pct(m['rr_se'])} ({m['rr_pairs']})"
            rr_mutual = "—" if "rr_mutual" not in m else f"{pct(m['rr_mutual'])} +- {pct(m['rr_mutual_se'])}"
            lines.append(f"| {name} | {shown} | {m['pairs']} | {pct(m['fmr'])} +- {pct(m['fmr_se'])} | {pct(m['fmr_mutual'])} | "
                         f"{pct(m['inlier_ratio'])} | {pct(m['inlier_ratio_mutual'])} | {rr} |" + (f" {rr_mutual} |" if mutual else ""))
    return "\n".join(lines)


def _sweep_table(c: dict) -> str:
    scenes = list(c["scenes"])
    lines = ["| FPFH radius | mean FMR % | mean IR % | " + " | ".join(f"{sc} FMR %" for sc in scenes) + " |",
             "|---|---|---|" + "---|" * len(scenes)]
    for fp, v in c["sweep"].items():
        mark = " (chosen)" if c["fpfh_best_radius"] is not None and fp == f"fpfh r={c['fpfh_best_radius']:g}" else ""
        lines.append(f"| {fp.split('=')[1]}{mark} | {pct(v['mean']['fmr'])} | {pct(v['mean']['inlier_ratio'])} | "
                     + " | ".join(pct(v[sc]["fmr"]) for sc in scenes) + " |")
    return "\n".join(lines)
