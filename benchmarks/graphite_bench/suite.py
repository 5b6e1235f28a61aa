"""``graphite bench``: the benchmark suite, Graphite and Open3D FPFH side by side in one run.

Writes Markdown tables (and a log-log speed plot when matplotlib is present) and returns the
figures. Objects are the meshes held out of training; the same poses, seeds and solver are used
for both methods.
"""

from __future__ import annotations

import dataclasses
import json
import platform
import resource
import time
from pathlib import Path

import numpy as np
import open3d as o3d
import torch

from graphite_features.config import RegistrationConfig
from graphite_features.extractor import GraphiteExtractor
from graphite_features.io.conversion import PointSet
from graphite_features.patches import select_seeds
from graphite_train.meshes import read_mesh_split

from .protocols import load_3dmatch_pair
from .speed import OTHER_SEEDS, ratios_markdown, speed_ratios
from .tasks import object_registration, scan_descriptor_matching, scan_registration
from .threedmatch import model_label

#: Object cases: name -> make_object_pair options.
OBJECT_CASES = {
    "clean": dict(noise_sigma=0.0, resample_target=False),
    "noise 0.01": dict(noise_sigma=0.01, resample_target=False),
    "resampled": dict(noise_sigma=0.0, resample_target=True),
    "resampled + noise 0.01": dict(noise_sigma=0.01, resample_target=True),
    "partial 70 %": dict(noise_sigma=0.0, resample_target=True, crop_ratio=0.7),
}


def _table(header: list[str], rows: list[list]) -> str:
    fmt = lambda v: f"{v:.4g}" if isinstance(v, float) else str(v)  # noqa: E731
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(fmt(v) for v in r) + " |" for r in rows]
    return "\n".join(lines)


def run_objects(data: Path, extractor: GraphiteExtractor, quick: bool, log) -> tuple[str, list[dict]]:
    held_out = read_mesh_split(data / "meshes").held_out
    pairs = 1 if quick else 5
    cases = {k: OBJECT_CASES[k] for k in (("resampled + noise 0.01", "partial 70 %") if quick else OBJECT_CASES)}
    fpfh_cfg = dataclasses.replace(RegistrationConfig(), fpfh_radius_factor=5.0)
    rows, records = [], []
    for case, opts in cases.items():
        for icp in ((True,) if quick else (False, True)):
            for method in ("fpfh", "graphite"):
                r = object_registration(held_out, features=method, pairs_per_mesh=pairs, seed=0, icp=icp,
                                        extractor=extractor if method == "graphite" else None,
                                        config=fpfh_cfg, **opts)
                records.append({"case": case, "icp": icp, "method": method, **r})
                rows.append([case, "yes" if icp else "no", method, r["rot_mse"], r["rot_rmse"], r["rot_mae"],
                             r["trans_mse"], r["trans_rmse"], r["trans_mae"], r["success_rate"], r["seconds_per_pair"]])
                log(f"objects {case:24s} icp={icp!s:5s} {method:8s} rot MAE {r['rot_mae']:.3f} success {r['success_rate']:.2f}")
    header = ["case", "ICP", "method", "rot MSE", "rot RMSE", "rot MAE", "t MSE", "t RMSE", "t MAE", "success (<5 deg)", "s / pair"]
    text = (f"Held-out meshes ({len(held_out)}: {', '.join(p.stem for p in held_out)}), {pairs} pose(s) each, 1024 points, "
            "DCP poses (<= 45 deg per axis, t in [-0.5, 0.5]); rotation errors are Euler angles in degrees (DCP), "
            "translations in unit-sphere units; noise on the target only.\n\n" + _table(header, rows))
    return text, records


def run_scans(data: Path, extractor: GraphiteExtractor, quick: bool, log) -> tuple[str, list[dict]]:
    src, ref, gt = load_3dmatch_pair(data / "scans" / "3dmatch_pair")
    rows, records = [], []
    seeds = range(1) if quick else range(10)
    for method, anchor in (("fpfh", "seeds"), ("graphite", "seeds"), ("graphite", "keypoints")):
        ext = extractor if method == "graphite" else None
        m = scan_descriptor_matching(src, ref, gt, features=method, extractor=ext, anchor=anchor)
        mm = m.pop("mutual")
        r = scan_registration(src, ref, gt, features=method, seeds=seeds, extractor=ext, anchor=anchor)
        label = method if method == "fpfh" else f"graphite ({anchor})"
        records.append({"method": label, "matching": m, "mutual": mm, "registration": r})
        rows.append([label, m["inlier_ratio"], mm["inlier_ratio"], m["feature_match_recall"], r["success_rate"],
                     r["median_rre"], r["median_rte"], r["seconds_per_run"]])
        log(f"scans {label:20s} inlier ratio {m['inlier_ratio']:.3f} registration success {r['success_rate']:.2f}")
    header = ["method", "inlier ratio", "inlier ratio (mutual)", "FMR (tau2 0.05)", f"success ({len(seeds)} seeds)",
              "median RRE deg", "median RTE m", "s / registration"]
    text = ("3DMatch pair (`../shared/data/scans/3dmatch_pair`), 2.5 cm voxel, 5000 random seeds per cloud, "
            "inlier within tau1 = 0.1 m; success: RRE < 15 deg and RTE < 0.3 m.\n\n" + _table(header, rows))
    return text, records


def _time_describe(fn, repeats: int) -> float:
    fn()
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def run_speed(data: Path, extractor: GraphiteExtractor, quick: bool, log, out_dir: Path) -> tuple[str, list[dict]]:
    """Descriptors per second vs cloud size and seed count (same process, normals precomputed)."""
    pcd = o3d.io.read_point_cloud(str(data / "scans" / "3dmatch_fragments" / "cloud_bin_0.ply"))
    sizes = [(0.025, 5000)] if quick else [(0.05, 1000), (0.025, 1000), (0.025, 5000), (0.0125, 5000), (0.0125, 20000), (0.006, 20000)]
    rows, records = [], []
    for voxel, n_seeds in sizes:
        down = pcd.voxel_down_sample(voxel)
        down.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
        pts = np.asarray(down.points)
        seeds = select_seeds(pts, n_seeds, default_count=n_seeds, rng_seed=0)
        ext = extractor.replace(patch_radius=6 * voxel)
        ps = PointSet(pts.copy(), np.asarray(down.normals).copy())
        param = o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100)
        repeats = 1 if quick or len(pts) > 100_000 else 2
        before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        t_g = _time_describe(lambda ext=ext, ps=ps, seeds=seeds: ext.describe(ps, seeds), repeats)
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        t_f = _time_describe(
            lambda down=down, param=param, seeds=seeds: o3d.pipelines.registration.compute_fpfh_feature(down, param, indices=seeds.tolist()),
            repeats)
        rec = {"voxel": voxel, "points": len(pts), "seeds": len(seeds), "graphite_s": t_g, "fpfh_s": t_f,
               "graphite_per_s": len(seeds) / t_g, "fpfh_per_s": len(seeds) / t_f, "ratio": t_f / t_g,
               "peak_rss_mib": peak / 1024, "rss_growth_mib": (peak - before) / 1024}
        records.append(rec)
        rows.append([voxel, len(pts), len(seeds), rec["graphite_per_s"], rec["fpfh_per_s"], rec["ratio"], rec["peak_rss_mib"]])
        log(f"speed {len(pts):7d} points {len(seeds):6d} seeds: graphite {rec['graphite_per_s']:.0f}/s fpfh {rec['fpfh_per_s']:.0f}/s")
    header = ["voxel m", "points", "seeds", "Graphite desc/s", "FPFH desc/s", "Graphite / FPFH rate", "peak RSS MiB"]
    text = (f"`cloud_bin_0.ply` voxelised; Graphite patches of {extractor.patch_size} points within 6 voxels, FPFH radius 5 voxels, "
            f"max_nn 100, both at the same seeds; torch threads {torch.get_num_threads()}.\n\n" + _table(header, rows))
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(7, 4.5))
        for key, label, colour in (("graphite_s", "Graphite", "tab:blue"), ("fpfh_s", "Open3D FPFH", "tab:orange")):
            ax.loglog([r["seeds"] for r in records], [r[key] for r in records], "o", color=colour, label=label)
            for r in records:
                ax.annotate(f"{r['points'] / 1000:.0f}k pts", (r["seeds"], r[key]), textcoords="offset points",
                            xytext=(6, -3), fontsize=7, color=colour)
        ax.set_xlabel("descriptors computed (seeds)")
        ax.set_ylabel("seconds")
        ax.set_title("Descriptor time: Graphite grows with seeds, FPFH with cloud points")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
        fig.tight_layout()
        fig.savefig(out_dir / "speed.png", dpi=100)
        plt.close(fig)
    except ImportError:
        pass
    return text, records


def machine_load() -> dict:
    """What slows timings down on this machine: cores, torch threads and the 1-minute load average."""
    import os

    cores = os.cpu_count() or 1
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return {"cores": cores, "torch_threads": torch.get_num_threads(), "load_average": round(load, 2)}


def describe_load(before: dict, after: dict | None = None) -> str:
    """One sentence on the load during a run, with a warning when other work shared the cores."""
    text = f"torch on {before['torch_threads']} threads of {before['cores']} cores, load average {before['load_average']:.1f}"
    if after is not None:
        text += f" at the start and {after['load_average']:.1f} at the end"
    if max(before["load_average"], (after or before)["load_average"]) > before["cores"]:
        text += " (the machine was busy: other processes shared the cores, so every timing is slower than on an idle machine)"
    return text


def run_3dmatch(data: Path, weights: list, quick: bool, log, out_dir: Path, options: dict) -> tuple[str, dict]:
    """The 3DMatch / 3DLoMatch benchmark over the scenes found, every model side by side
    (:func:`graphite_bench.threedmatch.evaluate`)."""
    from . import threedmatch

    r = threedmatch.evaluate(weights=weights, data=data, out=out_dir, quick=quick, log=log, **options)
    conditions = {c: {k: v[k] for k in ("mean", "scenes", "sweep", "fpfh_best_radius", "seconds")} for c, v in r["conditions"].items()}
    return threedmatch.markdown(r), {"conditions": conditions, "wall_s": r["wall_s"]}


def run_dragon(data: Path, weights, quick: bool, log, out_dir: Path, options: dict) -> tuple[str, dict]:
    """The dragon range-scan pairs (:func:`graphite_bench.dragon.evaluate`) for one model."""
    from . import dragon

    opts = {k: v for k, v in options.items() if k in ("cache", "workers", "progress")}
    r = dragon.evaluate(weights=weights, data=data, out=None, quick=quick, log=log, **opts)
    return dragon.markdown(r), {k: r[k] for k in ("summary", "sweep", "fpfh_best_radius", "seconds", "wall_s")}


def run_eth(data: Path, weights: list, quick: bool, log, out_dir: Path, options: dict) -> tuple[str, dict]:
    """The ETH outdoor benchmark, every model side by side (:func:`graphite_bench.eth.evaluate`)."""
    from . import eth

    r = eth.evaluate(weights=weights, data=data, out=out_dir, quick=quick, log=log, **options)
    return eth.markdown(r), {k: r[k] for k in ("mean", "scenes", "plain", "fpfh_best", "seconds", "wall_s")}


def run_reconstruct(data: Path, weights: list, quick: bool, log, out_dir: Path, options: dict) -> tuple[str, dict]:
    """Every scan of each validation scene in one frame, beside Open3D's multiway recipe (:func:`graphite_bench.reconstruction.evaluate`)."""
    from . import reconstruction

    r = reconstruction.evaluate(data=data, out=out_dir, quick=quick, log=log, weights=weights[0], **options)
    return reconstruction.markdown(r), {k: r[k] for k in ("scenes", "mean", "wall_s")}


def _json_value(v):
    return v.item() if isinstance(v, np.generic) else float(v)


def run_suite(out_dir: str | Path, *, quick: bool = False, data: str | Path = "../shared/data",
              weights=None, log=print, parts=("objects", "scans", "speed"), scan_options: dict | None = None,
              eth_options: dict | None = None, reconstruct_options: dict | None = None) -> dict:
    """Run the suite; write ``benchmarks.md`` (tables) and ``results.json`` into ``out_dir``.

    ``scan_options`` go to the real-scan parts (3dmatch: patch_radius, num_keypoints, cache, workers,
    progress; dragon: cache, workers, progress), ``eth_options`` to the ETH part (:func:`graphite_bench.eth.evaluate`'s
    keywords), ``reconstruct_options`` to the reconstruction part (:func:`graphite_bench.reconstruction.evaluate`'s);
    those parts also write their per-pair CSV, JSON and Markdown files into ``out_dir``.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    data = Path(data)
    models = list(weights) if isinstance(weights, (list, tuple)) else [weights]
    load_start = machine_load()
    log(f"machine: {describe_load(load_start)}")
    t0 = time.perf_counter()
    sections, results = [], {}
    runners = {"objects": run_objects, "scans": run_scans}
    real_scan = {"3dmatch": run_3dmatch, "dragon": run_dragon}
    for part in parts:
        if part == "reconstruct":
            text, rec = run_reconstruct(data, models, quick, log, out_dir, {k: v for k, v in (reconstruct_options or {}).items()
                                                                            if v is not None})
            sections.append(f"## {part}\n\n{text}\n")
            results[part] = rec
            continue
        if part in ("3dmatch", "eth"):
            text, rec = (run_3dmatch(data, models, quick, log, out_dir, dict(scan_options or {})) if part == "3dmatch"
                         else run_eth(data, models, quick, log, out_dir,  # None: the part's default, but for the sensor (None: not given)
                                      {k: v for k, v in (eth_options or {}).items() if v is not None or k == "viewpoint"}))
            sections.append(f"## {part}\n\n{text}\n")
            results[part] = rec
            continue
        for w in models:
            label = model_label(w)
            extractor = GraphiteExtractor(weights=w)
            if part == "speed":
                text, rec = run_speed(data, extractor, quick, log, out_dir)
                ratios = speed_ratios(data, repeats=1 if quick else 3, extractor=extractor, log=log, warm_up=not quick,
                                      other_seeds=() if quick else OTHER_SEEDS)
                text += "\n\n### Speed ratios against Open3D (one run, side by side)\n\n" + ratios_markdown(ratios)
                results.setdefault("speed_ratios", {})[label] = ratios
            elif part in real_scan:
                text, rec = real_scan[part](data, w, quick, log, out_dir, dict(scan_options or {}))
            else:
                text, rec = runners[part](data, extractor, quick, log)
            sections.append(f"## {part}: Graphite model {label}\n\n{text}\n")
            results.setdefault(part, {})[label] = rec
    machine = (f"{platform.machine()} {platform.processor() or ''}, {__import__('os').cpu_count()} cores; Python "
               f"{platform.python_version()}, torch {torch.__version__}, open3d {o3d.__version__}")
    elapsed = time.perf_counter() - t0
    load_end = machine_load()
    load_text = describe_load(load_start, load_end)
    log(f"done in {elapsed:.0f} s; {load_text}")
    header = (f"# Benchmark results\n\nProduced by `graphite bench{' --quick' if quick else ''} --out {out_dir}` "
              f"in {elapsed:.0f} s on {machine}; {load_text}.\n")
    (out_dir / "benchmarks.md").write_text(header + "\n" + "\n".join(sections))
    (out_dir / "results.json").write_text(json.dumps({"machine": machine, "load": {"start": load_start, "end": load_end},
                                                      "quick": quick, **results}, indent=2, default=_json_value))
    return results
