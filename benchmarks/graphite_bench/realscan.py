"""Run the pair protocol over a real-scan benchmark and write its tables.

A benchmark is a set of clouds (each with its keypoint indices) and named pair lists whose
records say which cloud is the source, which the target, and the ground-truth pose. Every
method describes the keypoints of every cloud once (cached); the pairs of the first list are
matched with every method and FPFH's radius is chosen by their feature-match recall; RANSAC
runs for Graphite and the chosen FPFH, which alone are matched on the other lists.
"""

from __future__ import annotations

import contextlib
import csv
import json
import multiprocessing
import os
import platform
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import open3d as o3d
import torch
from tqdm import tqdm

from graphite_features.threads import limit_threads

from .descriptors import DescriptorCache, FpfhMethod, GraphiteMethod
from .pair_protocol import RansacSettings, Thresholds, match_pair, registration_fields, summarize


@dataclass(frozen=True)
class Pair:
    """One registration problem: ``source`` and ``target`` cloud ids; ``T_gt`` (4, 4) maps source into target.

    ``group`` names the part of a benchmark the pair belongs to (a 3DMatch scene); records carry it.
    """

    name: str
    source: str
    target: str
    T_gt: np.ndarray
    overlap: float | None = None
    group: str = ""


def draw_keypoints(num_points: int, count: int, seed: int, cloud_number: int) -> np.ndarray:
    """``min(count, num_points)`` distinct random indices, sorted, from ``default_rng((seed, cloud_number))``."""
    rng = np.random.default_rng((seed, cloud_number))
    return np.sort(rng.choice(num_points, size=min(count, num_points), replace=False)).astype(np.int64)


def machine_line() -> str:
    """CPU count, torch threads and load average: the context every timing needs."""
    load = ", ".join(f"{v:.2f}" for v in os.getloadavg())
    return (f"{platform.machine()}, {os.cpu_count()} CPU cores, torch {torch.__version__} with {torch.get_num_threads()} threads, "
            f"open3d {o3d.__version__}, load average {load}")


def run_benchmark(clouds: dict[str, np.ndarray], keypoints: dict[str, np.ndarray], pair_lists: dict[str, Sequence[Pair]],
                  methods: Sequence, th: Thresholds, ransac: RansacSettings, *, cache: DescriptorCache, workers: int = 2,
                  register: bool = True, show_progress: bool = True, log: Callable[[str], None] = print,
                  ransac_pairs: set[str] | None = None, choose: Callable[[list[dict]], tuple] | None = None) -> dict:
    """Describe, match, choose the FPFH radius, register; returns the per-pair records and summaries.

    Args:
        clouds: cloud id -> (N, 3) float64 points.
        keypoints: cloud id -> (K,) sorted int64 indices into that cloud.
        pair_lists: list name (e.g. "3DMatch") -> pairs; the first list chooses FPFH's radius.
        methods: :class:`GraphiteMethod` and/or :class:`FpfhMethod` objects (several radii allowed).
        th, ransac: protocol thresholds and RANSAC settings.
        cache: descriptor cache; workers: processes for matching and RANSAC.
        register: run RANSAC (False: feature-matching figures only, no ``rr``; minutes faster).
        ransac_pairs: names of the pairs RANSAC runs on (None: every pair); the others are matched only,
            and registration recall is over the registered pairs (``rr_pairs`` of the summaries).
        choose: key of FPFH's radius choice from one radius's records on the first list, the highest
            wins (default: feature-match recall, ties to the mean inlier ratio, over all its pairs).

    Returns:
        ``records`` (per pair and method), ``summary`` (list -> method label -> figures),
        ``sweep`` (first list -> FPFH name -> figures without RANSAC), ``fpfh_best`` (name or None),
        ``describe_seconds`` (method name -> seconds, as first computed) and ``seconds`` (stage -> wall time).
    """
    stage, t_start = {}, time.perf_counter()
    needed = sorted({c for pairs in pair_lists.values() for p in pairs for c in (p.source, p.target)}, key=str)
    desc: dict[tuple[str, str], np.ndarray] = {}
    describe_seconds: dict[str, float] = {}
    bar = tqdm(total=len(needed) * len(methods), desc="descriptors", unit="cloud", disable=not show_progress, file=sys.stderr)
    for m in methods:
        describe_seconds[m.name] = 0.0
        for cid in needed:
            d, sec = cache.get(m, clouds[cid], keypoints[cid])
            desc[m.name, cid] = d
            describe_seconds[m.name] += sec
            bar.update()
    bar.close()
    stage["describe"] = time.perf_counter() - t_start

    t0 = time.perf_counter()
    names = [m.name for m in methods]
    graphite = [m.name for m in methods if isinstance(m, GraphiteMethod)]
    ransac_for = graphite if register else []
    fpfh = [m for m in methods if isinstance(m, FpfhMethod)]
    context = ({c: clouds[c][keypoints[c]] for c in needed}, desc, th, ransac)
    first, *others = pair_lists
    on = (lambda p, names: names) if ransac_pairs is None else (lambda p, names: names if p.name in ransac_pairs else [])
    matched: dict[str, dict[str, list[dict]]] = {name: {} for name in pair_lists}

    def collect(rows: list[list[dict]]) -> None:
        for job_rows in rows:
            for r in job_rows:
                matched[r["benchmark"]].setdefault(r["method"], []).append(r)

    with _job_runner(context, workers) as run:
        # 1. The first list with every method (the FPFH sweep), RANSAC for Graphite.
        collect(_run_jobs(run, [(first, p, names, on(p, ransac_for)) for p in pair_lists[first]], f"{first}: match all", show_progress))
        sweep = {first: {m.name: summarize(matched[first][m.name], th) for m in fpfh}}
        key = ((lambda m: choose(matched[first][m.name])) if choose is not None
               else (lambda m: (sweep[first][m.name]["fmr"], sweep[first][m.name]["inlier_ratio"])))
        best = max(fpfh, key=key) if fpfh else None
        registered = graphite + ([best.name] if best else [])
        # 2. RANSAC for the chosen FPFH on the first list; Graphite and the chosen FPFH on the others.
        if best is not None and register:
            todo = [p for p in pair_lists[first] if on(p, [best.name])]
            poses = _run_jobs(run, [(first, p, [best.name], [best.name]) for p in todo], f"{first}: RANSAC {best.name}", show_progress)
            rows_of = {r["pair"]: r for r in matched[first][best.name]}
            for (r,) in poses:
                rows_of[r["pair"]].update({k: v for k, v in r.items() if k.startswith(("rre", "rte", "success"))})
        for name in others:
            collect(_run_jobs(run, [(name, p, registered, on(p, registered) if register else []) for p in pair_lists[name]],
                              f"{name}: match{' + RANSAC' if register else ''}", show_progress))
    stage["match_and_ransac"] = time.perf_counter() - t0

    summary = {name: {("fpfh" if best is not None and n == best.name else n): {**summarize(matched[name][n], th), "method": n}
                      for n in registered} for name in pair_lists}
    records = [row for name in pair_lists for n in names if n in matched[name] for row in matched[name][n]]
    stage["total"] = time.perf_counter() - t_start
    log(f"describe {stage['describe']:.1f} s (cache: {cache.hits} read, {cache.misses} computed), matching and RANSAC "
        f"{stage['match_and_ransac']:.1f} s ({workers} workers); {machine_line()}")
    return {"records": records, "summary": summary, "sweep": sweep, "fpfh_best": best.name if best else None,
            "fpfh_best_radius": best.radius if best else None, "describe_seconds": describe_seconds, "seconds": stage}


_CONTEXT: tuple = ()


def _init_worker(context: tuple, threads: int | None) -> None:
    global _CONTEXT
    _CONTEXT = context
    if threads is not None:
        torch.set_num_threads(threads)


def worker_context() -> tuple:
    """The context :func:`_job_runner` gave this process (what its jobs read)."""
    return _CONTEXT


def _pair_job(job: tuple) -> list[dict]:
    """Match one pair with the named methods; RANSAC for those in ``register``. Reads the worker's context."""
    list_name, p, names, register = job
    kp, desc, th, ransac = _CONTEXT
    rows = []
    for name in names:
        r = match_pair(kp[p.source], kp[p.target], desc[name, p.source], desc[name, p.target], p.T_gt, th.tau1)
        if name in register:
            r.update(registration_fields(kp[p.source], kp[p.target], r, p.T_gt, th, ransac))
        del r["corres"], r["corres_mutual"]
        rows.append({"benchmark": list_name, "group": p.group, "pair": p.name, "overlap": p.overlap, "method": name, **r})
    return rows


@contextlib.contextmanager
def _job_runner(context: tuple, workers: int, job: Callable[[tuple], list[dict]] | None = None):
    """A ``map(jobs)`` running ``job`` (default :func:`_pair_job`, a module-level function that reads
    :func:`worker_context`) in order: here, or in ``workers`` spawned processes.

    Each runs one torch thread: under load one thread per process does more than two threads in
    one (the brute-force matching ran 2x faster with 1 thread than with 2 on the busy 2-core machine).
    """
    job = job or _pair_job
    if workers <= 1:
        with limit_threads(1):  # the caller's thread counts come back afterwards
            _init_worker(context, None)
            try:
                yield lambda jobs: map(job, jobs)
            finally:
                _init_worker((), None)
    else:
        with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                                 initializer=_init_worker, initargs=(context, 1)) as pool:
            yield lambda jobs: pool.map(job, jobs, chunksize=1 if job is not _pair_job else 8)


def _run_jobs(run, jobs: list[tuple], what: str, show_progress: bool) -> list[list[dict]]:
    out = []
    with tqdm(total=len(jobs), desc=what, unit="pair", disable=not show_progress, file=sys.stderr) as bar:
        for rows in run(jobs):
            out.append(rows)
            bar.update()
    return out


CSV_FIELDS = ("benchmark", "sensor", "group", "pair", "overlap", "method", "inlier_ratio", "inlier_ratio_mutual", "matches", "matches_mutual",
              "rre", "rte", "success")


def write_outputs(out: Path, stem: str, result: dict, markdown: str, settings: dict, fields: Sequence[str] = CSV_FIELDS) -> None:
    """``{stem}_pairs.csv`` (one row per pair and method, columns ``fields``), ``{stem}.json`` and ``{stem}.md`` in ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    with open(out / f"{stem}_pairs.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(fields), extrasaction="ignore")
        w.writeheader()
        for r in result["records"]:
            w.writerow({k: ("" if r.get(k) is None else (f"{r[k]:.6g}" if isinstance(r.get(k), float) else r.get(k))) for k in fields})
    payload = {k: v for k, v in result.items() if k != "records"}
    (out / f"{stem}.json").write_text(json.dumps({**payload, "settings": settings}, indent=2, default=_json_default))
    (out / f"{stem}.md").write_text(markdown)


def _json_default(v):
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    if hasattr(v, "__dataclass_fields__"):
        return asdict(v)
    raise TypeError(f"not JSON serialisable: {type(v).__name__}")


def pct(v) -> str:
    return "—" if v is None else f"{100 * v:.1f}"


def summary_table(result: dict) -> str:
    """Markdown: one row per pair list and method (Graphite beside the chosen FPFH); an "RR mutual"
    column where RANSAC also ran on the mutual matches."""
    mutual = any("rr_mutual" in s for methods in result["summary"].values() for s in methods.values())
    lines = ["| benchmark | method | pairs | FMR % | FMR mutual % | IR % | IR mutual % | mutual matches | RR % | median RRE deg | median RTE |"
             + (" RR mutual % |" if mutual else ""),
             "|---|---|---|---|---|---|---|---|---|---|---|" + ("---|" if mutual else "")]
    for name, methods in result["summary"].items():
        for label, s in methods.items():
            shown = label if label != "fpfh" else f"FPFH (best: {s['method'].split('=')[1]})"
            rre = "—" if s.get("median_rre") is None else f"{s['median_rre']:.2f}"
            rte = "—" if s.get("median_rte") is None else f"{s['median_rte']:.3g}"
            lines.append(f"| {name} | {shown} | {s['pairs']} | {pct(s['fmr'])} | {pct(s['fmr_mutual'])} | {pct(s['inlier_ratio'])} | "
                         f"{pct(s['inlier_ratio_mutual'])} | {s['matches_mutual']:.0f} | {pct(s.get('rr'))} | {rre} | {rte} |"
                         + (f" {pct(s.get('rr_mutual'))} |" if mutual else ""))
    return "\n".join(lines)


def sweep_table(result: dict) -> str:
    """Markdown: FPFH feature-matching figures per radius and pair list."""
    names = list(result["sweep"])
    header = "| FPFH radius | " + " | ".join(f"{n} FMR % | {n} FMR mutual % | {n} IR %" for n in names) + " |"
    lines = [header, "|---|" + "---|---|---|" * len(names)]
    for fp in result["sweep"][names[0]]:
        cells = []
        for n in names:
            s = result["sweep"][n][fp]
            cells += [pct(s["fmr"]), pct(s["fmr_mutual"]), pct(s["inlier_ratio"])]
        mark = " (chosen)" if fp == result["fpfh_best"] else ""
        lines.append(f"| {fp.split('=')[1]}{mark} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
