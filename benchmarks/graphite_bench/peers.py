"""Against the fastest pip-installable peer: KISS-Matcher, Open3D's tutorial pipeline and ``register``, in one process.

Every method registers the same seeded validation pairs in one process, called as a user calls it
on the raw clouds, and is scored with the same test (RRE < 15 deg and RTE < 0.3 m):

* **KISS-Matcher** (the ``kiss-matcher`` package: voxelisation, Faster-PFH, matching, ROBIN
  pruning, GNC-TLS): ``KISSMatcher(KISSMatcherConfig(voxel_size=v)).estimate(source, target)`` on
  (N, 3) float32 arrays (the matcher's construction and the float32 copies are timed), at each
  voxel of the sweep (``--kiss-voxels``: 0.025 / 0.0375 / 0.05 m indoors; ``--kiss-eth-voxels``: 0.1 /
  0.2 / 0.3 m on ETH). Its solution's ``rotation`` and ``translation`` map the source into the
  target (``tests/test_bench_peers.py`` checks it on a pair with ground truth).
* **KISS-Matcher + ICP**: that pose refined as the tutorial refines: both clouds voxelised at the
  benchmark's voxel (2.5 cm indoors, 5 cm on ETH) with normals within 2 voxels (``prepare_cloud``),
  then point-to-plane ICP within 0.4 voxels (``refine_icp``); its time is KISS-Matcher's plus this.
  The voxel whose ICP row has the highest mean recall over the scenes (over both indoor lists
  indoors; ties to KISS-Matcher alone's recall, then to the faster) is KISS-Matcher's best, and its
  ICP row is the reference of every time ratio.
* **Open3D's tutorial pipeline** (:mod:`graphite_bench.plain_pipeline`: FPFH at 5 voxels, feature
  RANSAC, ICP) at the benchmark's voxel, normals facing the sensor. Its RANSAC scores every
  hypothesis on every point, about 4 minutes a 5 cm ETH pair, so on ETH it runs on a seeded subset
  of ``--eth-tutorial-pairs`` pairs a scene (eth.py's subset for it); its ratio is taken against
  the reference on the same pairs.
* ``register(source, target, voxel_size=v, viewpoint=(0, 0, 0), features="fpfh")`` and with
  Graphite as a user calls it: the default model indoors, ``features="graphite-outdoor"`` on ETH.
  Whatever ``register`` is on the checkout is what is measured.

Pairs, per list and scene: indoors the seeded subset of ``--pairs`` records that ``graphite bench
--parts 3dmatch --max-pairs N`` scores (3DMatch and 3DLoMatch lists of the 3DMatch validation
scenes, 2.5 cm, each fragment in its first camera's frame, the sensor at (0, 0, 0)); on ETH the
subset ``graphite bench --parts eth --max-pairs N`` scores (5 cm, the sensor at each scan's origin).
On each pair the methods run one after the other, their order rotated by one from pair to pair so
that every method takes every place in turn and the machine's load drift reaches them alike.
Seconds are ``time.perf_counter`` around the call (reading the clouds excluded); before each
benchmark one untimed ``register`` call with its Graphite model loads the model. Threads: each
library's own default (what a user gets), or ``--threads N``: the process pinned to N cores
(``sched_setaffinity``, which KISS-Matcher's thread pool follows), torch and Open3D on N threads
and ``register(num_threads=N)``.

Reported per list: each method's registration recall per scene and as the mean over the scenes,
its median seconds a pair per scene and over all the list's pairs, and that median over the
reference's median on the same pairs (and over KISS-Matcher alone's at the best voxel). Validation data only.

    python -m graphite_bench.peers [--pairs 10] [--lists 3DMatch 3DLoMatch ETH] [--scenes NAME ...]
        [--kiss-voxels 0.025 0.0375 0.05] [--kiss-eth-voxels 0.1 0.2 0.3] [--eth-tutorial-pairs 2] [--threads N]
        [--out bench_results]
    python -m graphite_bench.peers --tables-from bench_results    # the tables of a run, drawn afresh from its files
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from .realscan import Pair, pct

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"
INDOOR_LISTS = ("3DMatch", "3DLoMatch")
ETH_LIST = "ETH"
LISTS = (*INDOOR_LISTS, ETH_LIST)
#: Pairs per list and scene.
PAIRS = 10
KISS_VOXELS = (0.025, 0.0375, 0.05)
KISS_ETH_VOXELS = (0.1, 0.2, 0.3)
#: ETH pairs a scene for Open3D's tutorial pipeline (a seeded subset of the scored pairs).
ETH_TUTORIAL_PAIRS = 2
SENSOR = (0.0, 0.0, 0.0)
TUTORIAL = "open3d tutorial"
#: ICP's correspondence distance after KISS-Matcher, in voxels of the benchmark (the tutorial's).
ICP_DISTANCE_VOXELS = 0.4
CSV_FIELDS = ("list", "scene", "pair", "method", "place", "rre", "rte", "success", "seconds")


@dataclass(frozen=True)
class Setting:
    """One benchmark's settings: ``group`` ("indoor" or "eth"), the registration ``voxel`` (metres; also
    the tutorial's and the ICP's), KISS-Matcher's ``kiss_voxels`` and ``register``'s Graphite model."""

    group: str
    voxel: float
    kiss_voxels: tuple[float, ...]
    graphite: str


class Job(NamedTuple):
    """One pair of one list, and whether Open3D's tutorial pipeline runs on it."""

    list_name: str
    pair: Pair
    tutorial: bool = True


def group_of(list_name: str) -> str:
    return "eth" if list_name == ETH_LIST else "indoor"


def settings_for(kiss_voxels: Sequence[float] = KISS_VOXELS, kiss_eth_voxels: Sequence[float] = KISS_ETH_VOXELS) -> dict[str, Setting]:
    """The indoor (2.5 cm, the default model) and ETH (5 cm, graphite-outdoor) settings."""
    from .eth import VOXEL as ETH_VOXEL
    from .threedmatch import VOXEL

    return {"indoor": Setting("indoor", VOXEL, tuple(float(v) for v in kiss_voxels), "graphite"),
            "eth": Setting("eth", ETH_VOXEL, tuple(float(v) for v in kiss_eth_voxels), "graphite-outdoor")}


def kiss_label(voxel: float, icp: bool = False) -> str:
    return f"kiss-matcher {voxel:g}" + (" + icp" if icp else "")


def register_label(features: str) -> str:
    return f"register {features}"


def select_pairs(data: str | os.PathLike, lists: Sequence[str] = LISTS, scenes: Sequence[str] | None = None,
                 count: int = PAIRS, eth_tutorial_pairs: int = ETH_TUTORIAL_PAIRS) -> list[Job]:
    """The pairs of a run, list by list and scene by scene.

    Indoors, ``count`` records a scene and list drawn as ``threedmatch.load_pairs(max_pairs=count)``
    draws them; on ETH, those ``eth.subset(..., count, eth.PAIR_SEED)`` draws, Open3D's tutorial on
    ``eth_tutorial_pairs`` of them a scene (``eth.subset(..., PAIR_SEED + 1)``); indoors it runs on
    every pair. ``scenes``: scene folders (default: every validation scene found for each list).

    Raises:
        InvalidArgumentError: an unknown list or scene, or no scene for a list.
    """
    from graphite_features.errors import InvalidArgumentError

    from . import eth, threedmatch

    root = Path(data) / threedmatch.SCANS
    unknown = [name for name in lists if name not in LISTS]
    if unknown or not lists:
        raise InvalidArgumentError(f"lists must be among {LISTS}, got {list(lists)}")
    found = {"indoor": threedmatch.find_scenes(data), "eth": eth.find_scenes(data)}
    if scenes is not None:
        missing = [s for s in scenes if s not in found["indoor"] + found["eth"]]
        if missing:
            raise InvalidArgumentError(f"no validation scene folder {missing} under {str(root)!r} "
                                       f"(found: {', '.join(found['indoor'] + found['eth']) or 'none'})")
    jobs = []
    for name in lists:
        group = group_of(name)
        chosen = [s for s in found[group] if scenes is None or s in scenes]
        if not chosen:
            raise InvalidArgumentError(f"no scene for the {name} list under {str(root)!r} (scenes asked: {scenes or 'all'})")
        for scene in chosen:
            if group == "indoor":
                jobs += [Job(name, p) for p in threedmatch.scene_pairs(root, scene, name, max_pairs=count)]
            else:
                listed = eth.subset(threedmatch.scene_pairs(root, scene, eth.PAIR_LIST), count, eth.PAIR_SEED)
                tutorial = {p.name for p in eth.subset(listed, eth_tutorial_pairs, eth.PAIR_SEED + 1)} if eth_tutorial_pairs else set()
                jobs += [Job(name, p, p.name in tutorial) for p in listed]
    return jobs


def _kiss_matcher():
    try:
        import kiss_matcher
    except ImportError:
        raise SystemExit("graphite bench peers needs the kiss-matcher package (a dependency of the benchmark harness: "
                         "pip install -e ./benchmarks, or pip install kiss-matcher)") from None
    return kiss_matcher


def kiss_matcher_pose(source: np.ndarray, target: np.ndarray, voxel: float) -> tuple[np.ndarray, bool]:
    """KISS-Matcher on raw clouds (N, 3) and (M, 3) at ``voxel`` (metres): ((4, 4) pose mapping source into
    target, whether its solver calls the solution valid)."""
    km = _kiss_matcher()
    matcher = km.KISSMatcher(km.KISSMatcherConfig(voxel_size=float(voxel)))
    solution = matcher.estimate(np.asarray(source, dtype=np.float32), np.asarray(target, dtype=np.float32))
    T = np.eye(4)
    T[:3, :3] = np.asarray(solution.rotation, dtype=np.float64)
    T[:3, 3] = np.asarray(solution.translation, dtype=np.float64).reshape(3)
    return T, bool(solution.valid)


def refine_after(source: np.ndarray, target: np.ndarray, transformation: np.ndarray, voxel: float) -> np.ndarray:
    """The tutorial's refinement of a pose: both raw clouds voxelised at ``voxel`` with normals (``prepare_cloud``),
    point-to-plane ICP within 0.4 voxels (``refine_icp``); the (4, 4) refined pose."""
    from graphite_features.pipeline import prepare_cloud, refine_icp

    src, tgt = prepare_cloud(source, voxel), prepare_cloud(target, voxel)
    return np.asarray(refine_icp(src, tgt, transformation, ICP_DISTANCE_VOXELS * voxel).transformation)


#: A method step: (source, target) -> [(label, pose (4, 4), seconds)]; one KISS-Matcher step gives two rows.
Step = Callable[[np.ndarray, np.ndarray], list[tuple[str, np.ndarray, float]]]


def steps_for(setting: Setting, *, tutorial: bool, threads: int | None = None) -> list[tuple[str, Step]]:
    """The steps one pair runs, in their base order: KISS-Matcher at each voxel (with its ICP row), Open3D's
    tutorial (where ``tutorial``), ``register`` with FPFH and with the setting's Graphite model."""
    import graphite_features as gf

    from .plain_pipeline import register_tutorial

    v = setting.voxel

    def kiss(voxel: float) -> Step:
        def run(src, tgt):
            t0 = time.perf_counter()
            T, _ = kiss_matcher_pose(src, tgt, voxel)
            t1 = time.perf_counter()
            refined = refine_after(src, tgt, T, v)
            t2 = time.perf_counter()
            return [(kiss_label(voxel), T, t1 - t0), (kiss_label(voxel, icp=True), refined, t2 - t0)]
        return run

    def timed(label: str, fn) -> Step:
        def run(src, tgt):
            t0 = time.perf_counter()
            T = fn(src, tgt).transformation
            return [(label, np.asarray(T), time.perf_counter() - t0)]
        return run

    def register(features: str):
        return lambda src, tgt: gf.register(src, tgt, voxel_size=v, viewpoint=SENSOR, features=features, num_threads=threads)

    steps = [(kiss_label(k), kiss(k)) for k in setting.kiss_voxels]
    if tutorial:
        steps.append((TUTORIAL, timed(TUTORIAL, lambda src, tgt: register_tutorial(src, tgt, v, viewpoint=SENSOR))))
    steps += [(register_label(f), timed(register_label(f), register(f))) for f in ("fpfh", setting.graphite)]
    return steps


def method_order(setting: Setting) -> list[str]:
    """Every method label of a setting in table order: KISS-Matcher by voxel (each with its ICP row), the
    tutorial, ``register`` with FPFH and with Graphite."""
    return [label for v in setting.kiss_voxels for label in (kiss_label(v), kiss_label(v, True))] + [
        TUTORIAL, register_label("fpfh"), register_label(setting.graphite)]


def rotated(items: Sequence, n: int) -> list:
    """``items`` rotated left by ``n``: pair n's method order."""
    k = n % len(items) if items else 0
    return list(items[k:]) + list(items[:k])


def pin_threads(threads: int) -> int:
    """Pin this process to ``threads`` of its cores (where the OS allows) and torch and Open3D to as many
    threads; returns the count in force. KISS-Matcher's thread pool sizes itself from the pinned cores when
    first used, so call this before it runs."""
    import open3d as o3d
    import torch

    if hasattr(os, "sched_setaffinity"):
        cores = sorted(os.sched_getaffinity(0))
        threads = min(threads, len(cores))
        os.sched_setaffinity(0, cores[:threads])
    torch.set_num_threads(threads)
    o3d.utility.set_max_threads(threads)
    return threads


def run(data: str | os.PathLike, jobs: Sequence[Job], settings: dict[str, Setting], *, threads: int | None = None,
        warm_up: bool = True, log: Callable[[str], None] = print) -> list[dict]:
    """Register every job's pair with every method; one record per pair and method.

    Records: ``list``, ``scene``, ``pair``, ``method``, ``place`` (0-based place in the pair's order),
    ``rre`` (deg), ``rte`` (m), ``success``, ``seconds``.
    """
    import graphite_features as gf

    from .pair_protocol import Thresholds, pose_errors
    from .threedmatch import SCANS

    th, clouds, records, warmed = Thresholds(), {}, [], set()

    def cloud(cid: str) -> np.ndarray:
        if cid not in clouds:
            clouds[cid] = np.load(Path(data) / SCANS / f"{cid}.npy").astype(np.float64)
        return clouds[cid]

    for n, job in enumerate(jobs):
        setting = settings[group_of(job.list_name)]
        src, tgt = cloud(job.pair.source), cloud(job.pair.target)
        if warm_up and setting.group not in warmed:  # the model's first load is not a pair's time
            gf.register(src, tgt, voxel_size=setting.voxel, viewpoint=SENSOR, features=setting.graphite, num_threads=threads)
            warmed.add(setting.group)
        steps = rotated(steps_for(setting, tutorial=job.tutorial, threads=threads), n)
        shown = []
        for place, (_, step) in enumerate(steps):
            for label, T, seconds in step(src, tgt):
                err = pose_errors(T, job.pair.T_gt, th)
                records.append({"list": job.list_name, "scene": job.pair.group, "pair": job.pair.name.split(":", 1)[1],
                                "method": label, "place": place, **err, "seconds": float(seconds)})
                shown.append(f"{label} {'ok' if err['success'] else 'no'} {seconds:.2f}s")
        log(f"[{n + 1}/{len(jobs)}] {job.list_name} {job.pair.name}: " + ", ".join(shown))
    return records


def _mean_over_lists(per_list: Sequence[dict], label: str, key: str) -> float:
    return float(np.mean([s["methods"][label][key] for s in per_list]))


def summarize(records: Sequence[dict], settings: dict[str, Setting]) -> dict:
    """Figures per list and method from :func:`run`'s records.

    Returns:
        ``lists``: list -> {``group``, ``reference`` (the best voxel's ICP label), ``methods``: label ->
        {``scenes``: scene -> {``rr``, ``median_s``, ``pairs``}, ``rr`` (mean over the scenes), ``median_s``
        (over all the list's pairs), ``pairs``, ``ratio`` (``median_s`` over the reference's median on the
        same pairs), ``ratio_kiss`` (the same over KISS-Matcher alone's at that voxel)}}; ``best_kiss_voxel``: group -> voxel.
    """
    lists: dict[str, dict] = {}
    for r in records:
        entry = lists.setdefault(r["list"], {"group": group_of(r["list"]), "methods": {}})
        m = entry["methods"].setdefault(r["method"], {"scenes": {}, "_s": {}})
        s = m["scenes"].setdefault(r["scene"], {"_ok": [], "_t": []})
        s["_ok"].append(bool(r["success"]))
        s["_t"].append(r["seconds"])
        m["_s"][r["scene"], r["pair"]] = r["seconds"]
    for entry in lists.values():
        for m in entry["methods"].values():
            for s in m["scenes"].values():
                s.update(rr=float(np.mean(s["_ok"])), median_s=float(np.median(s["_t"])), pairs=len(s["_ok"]))
            m["rr"] = float(np.mean([s["rr"] for s in m["scenes"].values()]))
            m["median_s"] = float(np.median(list(m["_s"].values())))
            m["pairs"] = len(m["_s"])
    for entry in lists.values():
        order = method_order(settings[entry["group"]])
        entry["methods"] = dict(sorted(entry["methods"].items(), key=lambda kv: order.index(kv[0]) if kv[0] in order else len(order)))
    best = {}
    for group, setting in settings.items():
        per_list = [e for e in lists.values() if e["group"] == group]
        voxels = [v for v in setting.kiss_voxels if per_list and all(kiss_label(v, True) in e["methods"] for e in per_list)]
        if not voxels:
            continue
        # recalls rounded: equal shares of pairs must tie whatever order the floats were summed in
        best[group] = max(voxels, key=lambda v: (round(_mean_over_lists(per_list, kiss_label(v, True), "rr"), 9),
                                                 round(_mean_over_lists(per_list, kiss_label(v), "rr"), 9),
                                                 -_mean_over_lists(per_list, kiss_label(v, True), "median_s")))
        for entry in per_list:
            entry["reference"] = kiss_label(best[group], True)
            ref, alone = entry["methods"][entry["reference"]]["_s"], entry["methods"][kiss_label(best[group])]["_s"]
            for m in entry["methods"].values():
                m["ratio"] = m["median_s"] / float(np.median([ref[k] for k in m["_s"]]))
                m["ratio_kiss"] = m["median_s"] / float(np.median([alone[k] for k in m["_s"]]))
    for entry in lists.values():
        for m in entry["methods"].values():
            del m["_s"]
            for s in m["scenes"].values():
                del s["_ok"], s["_t"]
    return {"lists": lists, "best_kiss_voxel": best}


def _short(scene: str) -> str:
    return scene.removeprefix("3dmatch_").removeprefix("eth_")


#: Rows of the summary table: (name, label of the method in a group's lists).
def summary_rows(summary: dict, settings: dict[str, Setting]) -> list[tuple[str, Callable[[str], str]]]:
    best = summary["best_kiss_voxel"]
    return [("KISS-Matcher, best voxel", lambda g: kiss_label(best[g]) if g in best else ""),
            ("KISS-Matcher + ICP, best voxel", lambda g: kiss_label(best[g], True) if g in best else ""),
            ("Open3D tutorial (FPFH 5 v)", lambda g: TUTORIAL),
            ('`register(features="fpfh")`', lambda g: register_label("fpfh")),
            ("`register`, Graphite", lambda g: register_label(settings[g].graphite))]


def _ratios(m: dict) -> list[str]:
    return [f"{m[k]:.2f}" if k in m else "—" for k in ("ratio", "ratio_kiss")]


def markdown(result: dict) -> str:
    """The summary table (each list's recall, median seconds and ratio), then one table per list with every method."""
    summary, s = result["summary"], result["settings"]
    settings = {g: Setting(**v) for g, v in s["settings"].items()}
    lists = list(summary["lists"])
    best = summary["best_kiss_voxel"]
    head = "| method | " + " | ".join(f"{name} RR % | {name} median s | {name} x KISS+ICP | {name} x KISS" for name in lists) + " |"
    lines = [head, "|---|" + "---|---|---|---|" * len(lists)]
    for name, label_of in summary_rows(summary, settings):
        cells = []
        for list_name in lists:
            entry = summary["lists"][list_name]
            m = entry["methods"].get(label_of(entry["group"]))
            cells += ["—"] * 4 if m is None else [pct(m["rr"]), f"{m['median_s']:.2f}", *_ratios(m)]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    voxels = "; ".join(f"{g}: {v:g} m" for g, v in best.items())
    threads = "each library's default" if s["threads"] is None else f"pinned to {s['threads']} cores"
    load = s["load"]
    text = (f"Seeded validation pairs, {s['pairs']} a list and scene ({', '.join(f'{n}: {k}' for n, k in s['pair_counts'].items())} pairs); "
            f"every method on every pair in one process, the order rotated from pair to pair"
            + (f"; Open3D's tutorial on ETH on {s['eth_tutorial_pairs']} pairs a scene" if ETH_LIST in lists else "")
            + ". RR: RRE < 15 deg and RTE < 0.3 m, mean over the scenes; seconds: "
            f"median a pair over the list's pairs; x KISS+ICP and x KISS: that median over KISS-Matcher + ICP's and KISS-Matcher "
            f"alone's (best voxel) on the same pairs. KISS-Matcher's best voxel: {voxels or '—'} (swept: "
            + "; ".join(f"{g}: {', '.join(f'{v:g}' for v in st.kiss_voxels)}" for g, st in settings.items()) + "). "
            f"Threads: {threads}.\n\nCommand: `{s['command']}`; wall time {result['wall_s']:.0f} s; kiss-matcher "
            f"{s['kiss_matcher']}, graphite_features {s['graphite_features']}; {result['machine']}; load average "
            f"{load['before']:.2f} at the start, {load['after']:.2f} at the end.\n\n")
    text += "\n".join(lines) + "\n"
    for list_name in lists:
        entry = summary["lists"][list_name]
        scenes = list(next(iter(entry["methods"].values()))["scenes"])
        head = ("| method | pairs | RR % | " + " | ".join(f"{_short(sc)} RR %" for sc in scenes) + " | median s | "
                + " | ".join(f"{_short(sc)} s" for sc in scenes) + " | x KISS+ICP | x KISS |")
        rows = [head, "|---|---|---|" + "---|" * len(scenes) + "---|" + "---|" * len(scenes) + "---|---|"]
        for label, m in entry["methods"].items():
            mark = " (best voxel)" if label in (entry.get("reference"), entry.get("reference", "").removesuffix(" + icp")) else ""
            per = [m["scenes"].get(sc) for sc in scenes]
            rows.append(f"| {label}{mark} | {m['pairs']} | {pct(m['rr'])} | " + " | ".join("—" if p is None else pct(p["rr"]) for p in per)
                        + f" | {m['median_s']:.2f} | " + " | ".join("—" if p is None else f"{p['median_s']:.2f}" for p in per)
                        + " | " + " | ".join(_ratios(m)) + " |")
        text += f"\n#### {list_name}\n\n" + "\n".join(rows) + "\n"
    return text


def evaluate(data: str | os.PathLike = DATA, out: str | os.PathLike | None = None, *, lists: Sequence[str] = LISTS,
             scenes: Sequence[str] | None = None, pairs: int = PAIRS, kiss_voxels: Sequence[float] = KISS_VOXELS,
             kiss_eth_voxels: Sequence[float] = KISS_ETH_VOXELS, eth_tutorial_pairs: int = ETH_TUTORIAL_PAIRS,
             threads: int | None = None, warm_up: bool = True, command: str | None = None,
             log: Callable[[str], None] = print) -> dict:
    """Run the peers comparison and summarize it; with ``out``, write ``peers_pairs.csv``, ``peers.json`` and ``peers.md``.

    Returns:
        dict with ``summary`` (:func:`summarize`), ``records``, ``settings``, ``machine`` and ``wall_s``.

    Raises:
        InvalidArgumentError: bad counts, voxels or threads, unknown lists or scenes.
    """
    import graphite_features
    from graphite_features.errors import InvalidArgumentError

    from .realscan import machine_line, write_outputs

    if pairs < 1 or eth_tutorial_pairs < 0 or (threads is not None and threads < 1):
        raise InvalidArgumentError(f"pairs must be >= 1, eth_tutorial_pairs >= 0 and threads >= 1, got {pairs}, "
                                   f"{eth_tutorial_pairs} and {threads}")
    if not kiss_voxels or not kiss_eth_voxels or not all(v > 0 for v in (*kiss_voxels, *kiss_eth_voxels)):
        raise InvalidArgumentError(f"KISS-Matcher voxels must be > 0, got {list(kiss_voxels)} and {list(kiss_eth_voxels)}")
    t0 = time.perf_counter()
    km = _kiss_matcher()
    settings = settings_for(kiss_voxels, kiss_eth_voxels)
    jobs = select_pairs(data, lists, scenes, pairs, eth_tutorial_pairs)
    if threads is not None:
        threads = pin_threads(threads)
    load_before = os.getloadavg()[0]
    log(f"peers: {len(jobs)} pairs ({', '.join(lists)}); {machine_line()}")
    records = run(data, jobs, settings, threads=threads, warm_up=warm_up, log=log)
    counts = {name: sum(j.list_name == name for j in jobs) for name in lists}
    used = {group_of(name) for name in lists}
    result = {"summary": summarize(records, {g: st for g, st in settings.items() if g in used}), "records": records,
              "machine": machine_line(), "wall_s": time.perf_counter() - t0}
    result["settings"] = {"data": str(data), "pairs": pairs, "pair_counts": counts, "lists": list(lists), "scenes": scenes,
                          "eth_tutorial_pairs": eth_tutorial_pairs, "threads": threads, "warm_up": warm_up,
                          "settings": {g: vars(st) | {"kiss_voxels": list(st.kiss_voxels)} for g, st in settings.items() if g in used},
                          "sensor": SENSOR, "icp_distance_voxels": ICP_DISTANCE_VOXELS, "kiss_matcher": km.__version__,
                          "graphite_features": graphite_features.__version__, "command": command or "graphite_bench.peers.evaluate(...)",
                          "load": {"before": load_before, "after": os.getloadavg()[0]}}
    if out is not None:
        write_outputs(Path(out), "peers", result, markdown(result), result["settings"], CSV_FIELDS)
    return result


def read_outputs(out: str | os.PathLike) -> dict:
    """A run's result from the files :func:`evaluate` wrote into ``out`` (``peers.json`` and ``peers_pairs.csv``),
    its summary computed afresh from the records (so tables of this version are drawn from an earlier run)."""
    import csv
    import json

    out = Path(out)
    saved = json.loads((out / "peers.json").read_text())
    with open(out / "peers_pairs.csv", newline="") as f:
        records = [dict(r, place=int(r["place"]), rre=float(r["rre"]), rte=float(r["rte"]), success=r["success"] == "True",
                        seconds=float(r["seconds"])) for r in csv.DictReader(f)]
    settings = {g: Setting(**{**v, "kiss_voxels": tuple(v["kiss_voxels"])}) for g, v in saved["settings"]["settings"].items()}
    return {**saved, "summary": summarize(records, settings), "records": records}


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    from graphite_features.errors import InvalidArgumentError

    argv = sys.argv[1:] if argv is None else list(argv)
    prog = prog or "python -m graphite_bench.peers"
    ap = argparse.ArgumentParser(prog=prog, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(DATA), help="the shared data folder (default: ../shared/data beside the checkout)")
    ap.add_argument("--pairs", type=int, default=PAIRS, help=f"pairs per list and scene, a seeded subset (default {PAIRS})")
    ap.add_argument("--lists", nargs="+", default=list(LISTS), choices=list(LISTS), help="pair lists (default: all three)")
    ap.add_argument("--scenes", nargs="+", default=None, metavar="NAME", help="scene folders (default: every validation scene)")
    ap.add_argument("--kiss-voxels", type=float, nargs="+", default=list(KISS_VOXELS), metavar="M",
                    help="KISS-Matcher's voxels swept indoors, metres (default {})".format(" ".join(f"{v:g}" for v in KISS_VOXELS)))
    ap.add_argument("--kiss-eth-voxels", type=float, nargs="+", default=list(KISS_ETH_VOXELS), metavar="M",
                    help="KISS-Matcher's voxels swept on ETH, metres (default {})".format(" ".join(f"{v:g}" for v in KISS_ETH_VOXELS)))
    ap.add_argument("--eth-tutorial-pairs", type=int, default=ETH_TUTORIAL_PAIRS, metavar="N",
                    help=f"ETH pairs a scene for Open3D's tutorial pipeline, about 4 minutes each (default {ETH_TUTORIAL_PAIRS}; 0 skips it)")
    ap.add_argument("--threads", type=int, default=None, metavar="N",
                    help="pin the process to N cores, every library on N threads (default: each library's own default)")
    ap.add_argument("--out", default="bench_results", help="folder for peers.md, peers.json, peers_pairs.csv (default bench_results)")
    ap.add_argument("--tables-from", default=None, metavar="DIR",
                    help="run nothing: print the tables of the run whose peers.json and peers_pairs.csv are in DIR")
    ap.add_argument("-q", "--quiet", action="store_true", help="no line a pair")
    args = ap.parse_args(argv)
    if args.tables_from:
        print(markdown(read_outputs(args.tables_from)))
        return 0
    log = (lambda msg: None) if args.quiet else (lambda msg: print(msg, file=sys.stderr, flush=True))
    try:
        result = evaluate(args.data, args.out, lists=args.lists, scenes=args.scenes, pairs=args.pairs, kiss_voxels=args.kiss_voxels,
                          kiss_eth_voxels=args.kiss_eth_voxels, eth_tutorial_pairs=args.eth_tutorial_pairs, threads=args.threads,
                          command=" ".join([prog, shlex.join(argv)]), log=log)
    except InvalidArgumentError as error:
        ap.error(str(error))
    print(markdown(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
