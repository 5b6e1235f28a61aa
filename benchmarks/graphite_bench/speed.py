"""Speed against Open3D FPFH, in one run: register and the drop-in against Open3D, descriptor throughput and memory.

``--ratios`` (also part of ``graphite bench --parts speed``): ``register`` on the 3DMatch pair
against FPFH + RANSAC + ICP, ``compute_graphite_feature`` on every point of the 2.5 cm fragment
against ``compute_fpfh_feature``, and ``register`` with one core kept busy by a process this
benchmark starts, against its quiet time; plus each stage's seconds (:func:`speed_ratios`).

Descriptor throughput and peak memory, Graphite vs Open3D FPFH, on one cloud:

Default case: ../shared/data/scans/3dmatch_fragments/cloud_bin_0.ply voxelised at
2.5 cm, 5000 farthest-point seeds, Graphite patches of the model's own radius and size (the
default model: 16 voxels, 128 spread members), FPFH with radius 0.125 m (5 voxels) and max_nn 100
at the same 5000 points. Normals are estimated once, before timing, for both. Each method runs in
its own process so its peak memory is its own. Graphite is timed twice: with keypoints and scores
(``describe``) and descriptors only (``describe(keypoints=False)``, what
``compute_graphite_feature`` and seed-anchored ``register`` run). Speed depends on the weights'
patch rules and widths (spread patches search 4x more neighbours), not on their values.
``--radius-voxels`` picks other radii timed with keypoints. ``--profile`` also prints where
Graphite's time goes (the extractor's torch.profiler labels: neighbour gather, LRF + features,
graph building, network).

    python -m graphite_bench.speed [--cloud PLY] [--voxel 0.025] [--seeds 5000] [--repeats 3] [--weights FILE] [--radius-voxels R ...]
        [--profile] [--ratios]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing as mp
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"  # beside a checkout of the repository
#: FPFH's best 3DMatch radius in the harness's sweep (metres) and the neighbour cap that lets the radius bound it.
BEST_FPFH_RADIUS, BEST_FPFH_MAX_NN = 0.30, 500
DEFAULT_CLOUD = DATA / "scans" / "3dmatch_fragments" / "cloud_bin_0.ply"
#: The 3DMatch pair's voxel (metres) and its sensor position: each fragment is in its first camera's frame.
VOXEL, SENSOR = 0.025, (0.0, 0.0, 0.0)


def _prepare(cloud: str, voxel: float, seeds: int):
    import numpy as np
    import open3d as o3d

    from graphite_features.patches import select_seeds

    pcd = o3d.io.read_point_cloud(cloud)
    if pcd.is_empty():
        raise SystemExit(f"cannot read {cloud}")
    down = pcd.voxel_down_sample(voxel)
    down.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
    pts = np.asarray(down.points)
    return down, pts, select_seeds(pts, seeds, default_count=seeds, rng_seed=0)


def _run(method: str, cloud: str, voxel: float, seeds: int, repeats: int, weights, threads, queue, radius_voxels=None,
         keypoints=True) -> None:
    import numpy as np
    import open3d as o3d
    import torch

    if threads:
        torch.set_num_threads(threads)
    down, pts, seed_idx = _prepare(cloud, voxel, seeds)
    if method == "graphite":
        import graphite_features as gf
        from graphite_features.io.conversion import PointSet

        radius = None if radius_voxels is None else radius_voxels * voxel
        ext = gf.GraphiteExtractor(weights=weights, patch_radius=radius, voxel_size=voxel)
        ps = PointSet(pts.copy(), np.asarray(down.normals).copy())
        fn = lambda: ext.describe(ps, seed_idx, keypoints=keypoints)  # noqa: E731
    else:
        param = o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100)
        idx = seed_idx.tolist()
        fn = lambda: o3d.pipelines.registration.compute_fpfh_feature(down, param, indices=idx)  # noqa: E731
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    shown = "model's" if radius_voxels is None else f"{radius_voxels:g}v"
    name = "fpfh" if method == "fpfh" else f"graphite R={shown}" + ("" if keypoints else " desc-only")
    queue.put({"method": name, "points": len(pts), "seeds": len(seed_idx), "best_s": min(times),
               "median_s": sorted(times)[len(times) // 2], "peak_rss_mib": peak / 1024, "rss_increase_mib": (peak - base) / 1024})


def measure(method: str, cloud: str, voxel: float, seeds: int, repeats: int = 3, weights=None, threads=None,
            radius_voxels: float | None = None, keypoints: bool = True) -> dict:
    """Run one method in a fresh process and return its timing and memory row."""
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_run, args=(method, cloud, voxel, seeds, repeats, weights, threads, q, radius_voxels, keypoints))
    p.start()
    row = q.get()
    p.join()
    row["descriptors_per_s"] = row["seeds"] / row["best_s"]
    return row


def print_profile(cloud: str, voxel: float, seeds: int, weights=None) -> None:
    """Time the extractor's labelled stages (torch.profiler record_function blocks) at the model's radius."""
    import numpy as np
    import torch
    from torch.profiler import profile

    import graphite_features as gf
    from graphite_features.io.conversion import PointSet

    down, pts, seed_idx = _prepare(cloud, voxel, seeds)
    ext = gf.GraphiteExtractor(weights=weights, voxel_size=voxel)
    ps = PointSet(pts.copy(), np.asarray(down.normals).copy())
    with profile(activities=[torch.profiler.ProfilerActivity.CPU]):
        ext.describe(ps, seed_idx)  # warm-up, the profiler's first session included
    for keypoints in (True, False):
        t0 = time.perf_counter()
        with profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
            ext.describe(ps, seed_idx, keypoints=keypoints)
        total = time.perf_counter() - t0
        stages = {e.key: e.cpu_time_total / 1e6 for e in prof.key_averages() if e.key.startswith("graphite.")}
        print(f"profile, {'with keypoints' if keypoints else 'descriptors only'} (total {total:.3f} s under the profiler):")
        for key in sorted(stages):
            print(f"  {key:36s} {stages[key]:7.3f} s  {100 * stages[key] / total:5.1f} %")
        top = sum(stages.get(k, 0.0) for k in ("graphite.gather", "graphite.frames", "graphite.graph", "graphite.network"))
        print(f"  {'other (seeding, copies, Python)':36s} {total - top:7.3f} s")


def _pair(data: Path):
    import numpy as np

    folder = data / "scans" / "3dmatch_pair"
    return np.load(folder / "src.npy"), np.load(folder / "ref.npy")


def register_stages(src, ref, voxel: float, features, num_threads: int, viewpoint=SENSOR) -> dict:
    """Seconds per stage of ``register(src, ref, voxel, features=features, viewpoint=viewpoint)``,
    its stages (:mod:`graphite_features.pipeline`, :mod:`graphite_features.cascade`) called one by one in
    ``register``'s order and thread blocks (the two clouds described as ``register`` describes them: at once
    on two threads or more with Graphite on the CPU). With Graphite the cascade's first pass is timed
    (``"first pass: describe"``, ``"first pass: pose"``); when it is accepted, ICP follows
    (``"first_pass_accepted"`` is then 1), else the rest is described and the full stages are timed.

    ``features``: "fpfh" or a GraphiteExtractor (e.g. ``default_extractor(voxel)``).
    """
    import numpy as np

    from graphite_features import pipeline
    from graphite_features.cascade import describe_rest_of, first_pass_positions, solve_first_pass
    from graphite_features.config import RegistrationConfig
    from graphite_features.registration import _describe_both, _for_both
    from graphite_features.threads import limit_threads

    cfg, times = RegistrationConfig(), {}
    sensors = (None, None) if viewpoint is None else (np.asarray(viewpoint, dtype=np.float64),) * 2

    def timed(name, fn):
        t0 = time.perf_counter()
        out = fn()
        times[name] = times.get(name, 0.0) + time.perf_counter() - t0
        return out

    with limit_threads(num_threads, open3d=True):
        src_d, tgt_d = (timed("downsample + normals", lambda c=c: pipeline.prepare_cloud(c, voxel, config=cfg))
                        for c in (src, ref))
        describer = features if features == "fpfh" else features.replace(num_threads=num_threads)
        seeds = [timed("seeds", lambda d=d, k=k: pipeline.pick_seeds(d, describer, config=cfg, seed=k))
                 for d, k in ((src_d, 0), (tgt_d, 1))]
    clouds = (src_d, tgt_d)
    icp_distance = cfg.icp_distance_factor * voxel
    if describer != "fpfh" and cfg.cascade and min(len(s) for s in seeds) > cfg.cascade_num_seeds:
        one = describer.replace(radius_scales=describer.options.radius_scales[:1])
        first = [first_pass_positions(c.points, s, cfg.cascade_num_seeds) for c, s in zip(clouds, seeds)]
        quick = timed("first pass: describe", lambda: _for_both(
            lambda i: one.describe(clouds[i], seeds[i][first[i]], keypoints=False, viewpoint=sensors[i]).descriptors,
            describer, num_threads))
        with limit_threads(num_threads, open3d=True):
            found = timed("first pass: pose", lambda: solve_first_pass(
                src_d, tgt_d, (quick[0], seeds[0][first[0]]), (quick[1], seeds[1][first[1]]), voxel, cfg, sensors=sensors))
        times["first_pass_accepted"] = float(found.accepted)
        if found.accepted:
            with limit_threads(num_threads, open3d=True):
                timed("ICP", lambda: pipeline.refine_icp(src_d, tgt_d, found.transformation, icp_distance, max_points=cfg.icp_points))
            times["total"] = sum(v for k, v in times.items() if k != "first_pass_accepted")
            return times

        def rest(i):
            return describe_rest_of(describer, clouds[i], seeds[i], first[i], quick[i], viewpoint=sensors[i]), seeds[i]

        desc = timed("describe", lambda: _for_both(rest, describer, num_threads))
    else:
        common = dict(features=describer, voxel_size=voxel, config=cfg, min_score=None, anchor="seeds")
        desc = timed("describe", lambda: _describe_both(clouds, seeds, sensors, common, lambda stage, done, total: None,
                                                        num_threads))
    with limit_threads(num_threads, open3d=True):
        matches = timed("match", lambda: pipeline.match_correspondences(*desc[0], *desc[1]))
        corres = timed("consistency filter", lambda: pipeline.filter_consistent(src_d, tgt_d, matches,
                                                                                cfg.consistency_distance_factor * voxel))
        result = timed("RANSAC", lambda: pipeline.solve_ransac(src_d, tgt_d, corres, cfg.ransac_distance_factor * voxel,
                                                               config=cfg))
        pose = result.transformation
        distance = cfg.consistency_distance_factor * voxel
        if pipeline.match_support(src_d, tgt_d, matches, pose, distance) < cfg.weak_support:
            pose = timed("consensus", lambda: pipeline.solve_consensus(
                src_d, tgt_d, pipeline.candidate_correspondences(*desc[0], *desc[1], k=cfg.match_candidates), distance,
                viewpoints=sensors, priors=np.asarray(pose)[None]).transformation)
        timed("ICP", lambda: pipeline.refine_icp(src_d, tgt_d, pose, icp_distance, max_points=cfg.icp_points))
    times["total"] = sum(v for k, v in times.items() if k != "first_pass_accepted")
    return times


def _best(fn, repeats: int, warm_up: bool = True) -> tuple[float, float]:
    """(best, median) seconds of ``repeats`` calls of ``fn`` (after one warm-up call)."""
    if warm_up:
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times), sorted(times)[len(times) // 2]


def _best_interleaved(fns, repeats: int, warm_up: bool = True) -> list[tuple[float, float]]:
    """:func:`_best` of each of ``fns``, their calls taking turns (a, b, c, a, b, c, ...) so that a
    change of the machine's speed during the run falls on all of them alike."""
    if warm_up:
        for fn in fns:
            fn()
    times = [[] for _ in fns]
    for _ in range(repeats):
        for fn, seen in zip(fns, times):
            t0 = time.perf_counter()
            fn()
            seen.append(time.perf_counter() - t0)
    return [(min(t), sorted(t)[len(t) // 2]) for t in times]


def _competitor() -> subprocess.Popen:
    """A process that keeps one core busy (pure-Python spin) until killed."""
    return subprocess.Popen([sys.executable, "-c", "while True: pass"])


#: Patches per cloud ``speed_ratios`` also times ``register`` at, beside the default (1500): the benchmark's
#: 5000 and the default before it, 2000.
OTHER_SEEDS = (5000, 2000)


def speed_ratios(data: Path = DATA, repeats: int = 3, extractor=None, log=print, warm_up: bool = True,
                 other_seeds: tuple[int, ...] = OTHER_SEEDS,
                 other_radius_scales: tuple[tuple[float, ...], ...] = ((1.0,),)) -> dict:
    """The three speed ratios against Open3D, measured in one run side by side.

    1. ``register`` on the 3DMatch pair (defaults, 2.5 cm): FPFH + RANSAC + ICP time / Graphite time.
    2. ``compute_graphite_feature`` on every point of ``cloud_bin_0.ply`` at 2.5 cm (the model's
       radius and patch size, one radius) against ``compute_fpfh_feature`` (5 voxels, 100): FPFH time / Graphite time.
    3. ``register`` with one core kept busy by a process started here, over its quiet time; also
       with every core (torch's own default, what ``register`` did before ``num_threads``).

    Also ``register`` with ``other_seeds`` patches per cloud (:mod:`graphite_bench.seed_curve`
    says what they cost in recall), at each of ``other_radius_scales`` (patch radii as multiples of
    the model's; those equal to its ``register`` default are skipped), and each stage's seconds for
    both pipelines. The drop-in describes at one radius,
    as ``compute_graphite_feature`` does. Best of
    ``repeats`` after a warm-up; ``os.getloadavg()`` before and after says how loaded the
    machine was.
    """
    import open3d as o3d

    import graphite_features as gf
    from graphite_features.config import RegistrationConfig
    from graphite_features.registration import default_extractor
    from graphite_features.threads import busy_cores_elsewhere, resolve_num_threads, usable_cores

    from .tasks import at_voxel

    reg = o3d.pipelines.registration
    # register's default extractor (the model's radius in voxels and register radii, graphite_num_seeds patches)
    # for the given weights
    ext = default_extractor(VOXEL) if extractor is None else at_voxel(extractor, VOXEL).replace(
        num_seeds=RegistrationConfig().graphite_num_seeds, radius_scales=extractor.settings.register_radius_scales)
    src, ref = _pair(data)
    out = {"load_before": os.getloadavg(), "cores": usable_cores(), "busy_elsewhere_at_start": busy_cores_elsewhere()}
    quiet_threads = resolve_num_threads(None)
    default_seeds = ext.options.num_seeds  # what register's default extractor describes
    g = _best(lambda: gf.register(src, ref, VOXEL, features=ext, viewpoint=SENSOR), repeats, warm_up)
    # the baseline is Open3D's own pipeline, FPFH + RANSAC + ICP, without register's consistency filter and
    # with RANSAC scoring every hypothesis on every source point
    plain = RegistrationConfig(consistency_filter=False, ransac_evaluation_points="all")
    f = _best(lambda: gf.register(src, ref, VOXEL, features="fpfh", config=plain, viewpoint=SENSOR), repeats, warm_up)
    wide = dataclasses.replace(plain, fpfh_radius_factor=BEST_FPFH_RADIUS / VOXEL, fpfh_max_nn=BEST_FPFH_MAX_NN)
    fw = _best(lambda: gf.register(src, ref, VOXEL, features="fpfh", config=wide, viewpoint=SENSOR), repeats, warm_up)
    ff = _best(lambda: gf.register(src, ref, VOXEL, features="fpfh", viewpoint=SENSOR), repeats, warm_up)
    out["model"] = ext.model_name
    out["register"] = {"graphite_s": g[0], "graphite_median_s": g[1], "fpfh_s": f[0], "fpfh_median_s": f[1],
                       "ratio": f[0] / g[0], "threads": quiet_threads, "seeds": default_seeds,
                       "radius_scales": list(ext.options.radius_scales),
                       "fpfh_best_radius_s": fw[0], "best_radius_ratio": fw[0] / g[0],
                       "fpfh_filtered_s": ff[0], "filtered_ratio": ff[0] / g[0]}
    log(f"register: graphite {g[0]:.2f} s, fpfh {f[0]:.2f} s (5 voxels), {fw[0]:.2f} s ({BEST_FPFH_RADIUS} m), ratios "
        f"{f[0] / g[0]:.3f} / {fw[0] / g[0]:.3f}; fpfh through register's consistency filter {ff[0]:.2f} s "
        f"({ff[0] / g[0]:.3f}) ({quiet_threads} threads)")
    out["register_other_seeds"] = {}
    for n in other_seeds:
        t = _best(lambda n=n: gf.register(src, ref, VOXEL, features=ext.replace(num_seeds=n), viewpoint=SENSOR), repeats, warm_up)
        out["register_other_seeds"][n] = {"graphite_s": t[0], "ratio": f[0] / t[0]}
        log(f"register, {n} seeds: graphite {t[0]:.2f} s, ratio {f[0] / t[0]:.3f}")
    if RegistrationConfig().ransac_evaluation_points is not None:
        every_point = RegistrationConfig(ransac_evaluation_points="all")
        t = _best(lambda: gf.register(src, ref, VOXEL, features=ext, config=every_point, viewpoint=SENSOR), repeats, warm_up)
        out["register_every_point_scored"] = {"graphite_s": t[0], "ratio": f[0] / t[0]}
        log(f"register, RANSAC scoring every source point: graphite {t[0]:.2f} s, ratio {f[0] / t[0]:.3f}")
    out["register_other_radii"] = {}
    for scales in other_radius_scales:
        if tuple(scales) == ext.options.radius_scales:
            continue
        other = ext.replace(radius_scales=tuple(scales))
        t = _best(lambda other=other: gf.register(src, ref, VOXEL, features=other, viewpoint=SENSOR), repeats, warm_up)
        name = ",".join(f"{x:g}" for x in other.options.radius_scales)
        out["register_other_radii"][name] = {"graphite_s": t[0], "ratio": f[0] / t[0], "best_radius_ratio": fw[0] / t[0]}
        log(f"register, radii x {name}: graphite {t[0]:.2f} s, ratios {f[0] / t[0]:.3f} / {fw[0] / t[0]:.3f}")
    one_radius = ext.replace(radius_scales=(1.0,))
    out["stages"] = {kind: register_stages(src, ref, VOXEL, describer, quiet_threads)
                     for kind, describer in (("graphite", ext), ("fpfh", "fpfh"))}

    pcd = o3d.io.read_point_cloud(str(data / "scans" / "3dmatch_fragments" / "cloud_bin_0.ply")).voxel_down_sample(0.025)
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.05, max_nn=30))
    hybrid = o3d.geometry.KDTreeSearchParamHybrid
    g2, f2, f3 = _best_interleaved([
        lambda: gf.compute_graphite_feature(pcd, None, extractor=one_radius, viewpoint=SENSOR),
        lambda: reg.compute_fpfh_feature(pcd, hybrid(radius=0.125, max_nn=100)),
        lambda: reg.compute_fpfh_feature(pcd, hybrid(radius=BEST_FPFH_RADIUS, max_nn=BEST_FPFH_MAX_NN))], repeats, warm_up)
    n = len(pcd.points)
    out["drop_in"] = {"points": n, "graphite_s": g2[0], "fpfh_s": f2[0], "graphite_per_s": n / g2[0],
                      "fpfh_per_s": n / f2[0], "ratio": f2[0] / g2[0], "fpfh_best_radius_per_s": n / f3[0],
                      "best_radius_ratio": f3[0] / g2[0]}
    log(f"drop-in, {n} points: graphite {g2[0]:.2f} s, fpfh {f2[0]:.3f} s (5 voxels) / {f3[0]:.3f} s ({BEST_FPFH_RADIUS} m), "
        f"rate ratios {f2[0] / g2[0]:.3f} / {f3[0] / g2[0]:.3f}")

    spin = _competitor()
    try:
        time.sleep(0.5)
        busy_threads = resolve_num_threads(None)
        b = _best(lambda: gf.register(src, ref, VOXEL, features=ext, viewpoint=SENSOR), repeats, warm_up)
        every = _best(lambda: gf.register(src, ref, VOXEL, features=ext, viewpoint=SENSOR, num_threads=usable_cores()),
                      max(1, repeats - 2), warm_up)
    finally:
        spin.kill()
        spin.wait()
    out["busy"] = {"quiet_s": g[0], "busy_s": b[0], "busy_median_s": b[1], "ratio": b[0] / g[0], "threads": busy_threads,
                   "busy_every_core_s": every[0], "every_core_ratio": every[0] / g[0]}
    log(f"busy: {b[0]:.2f} s on {busy_threads} threads ({b[0] / g[0]:.2f}x quiet); on every core "
        f"{every[0]:.2f} s ({every[0] / g[0]:.2f}x)")
    out["load_after"] = os.getloadavg()
    return out


def _other_radii_rows(r: dict) -> list[str]:
    """The rows of ``register`` at patch radii other than the model's default ones."""
    reg_ = r["register"]
    default = " ".join(f"{s:g}" for s in reg_.get("radius_scales", [1.0]))
    return [f"| `register`, radii x {name.replace(',', ' ')} (the default: x {default}) | {v['graphite_s']:.2f} s | "
            f"FPFH + RANSAC + ICP {reg_['fpfh_s']:.2f} s / {reg_['fpfh_best_radius_s']:.2f} s ({BEST_FPFH_RADIUS} m) | "
            f"{v['ratio']:.2f} / {v['best_radius_ratio']:.2f} | — |" for name, v in r.get("register_other_radii", {}).items()]


def ratios_markdown(r: dict) -> str:
    """The ratios and the stage times of :func:`speed_ratios` as Markdown tables."""
    reg_, drop, busy = r["register"], r["drop_in"], r["busy"]
    lines = [f"Load average before / after: {r['load_before'][0]:.1f} / {r['load_after'][0]:.1f} on {r['cores']} cores "
             f"({r['busy_elsewhere_at_start']} kept busy by other processes at the start).", "",
             f"Graphite model: {r.get('model', '?')}.", "",
             "| measure | Graphite | Open3D / reference | ratio | target |", "| --- | --- | --- | --- | --- |",
             f"| `register`, 3DMatch pair, defaults ({reg_['seeds']} seeds, {reg_['threads']} threads) | {reg_['graphite_s']:.2f} s | "
             f"FPFH + RANSAC + ICP {reg_['fpfh_s']:.2f} s (5 voxels) | {reg_['ratio']:.2f} | >= 1.0 |",
             *([f"| `register`, against FPFH at {BEST_FPFH_RADIUS} m, max_nn {BEST_FPFH_MAX_NN} | {reg_['graphite_s']:.2f} s | "
                f"FPFH + RANSAC + ICP {reg_['fpfh_best_radius_s']:.2f} s | {reg_['best_radius_ratio']:.2f} | >= 1.0 |"]
               if "fpfh_best_radius_s" in reg_ else []),
             *([f"| `register`, against FPFH through the same consistency filter | {reg_['graphite_s']:.2f} s | "
                f"FPFH + filter + RANSAC + ICP {reg_['fpfh_filtered_s']:.2f} s | {reg_['filtered_ratio']:.2f} | — |"]
               if "fpfh_filtered_s" in reg_ else []),
             *([f"| `register`, RANSAC scoring every source point (`ransac_evaluation_points='all'`) | "
                f"{r['register_every_point_scored']['graphite_s']:.2f} s | FPFH + RANSAC + ICP {reg_['fpfh_s']:.2f} s | "
                f"{r['register_every_point_scored']['ratio']:.2f} | — |"] if "register_every_point_scored" in r else []),
             *(f"| `register`, `num_seeds={n}` | {v['graphite_s']:.2f} s | FPFH + RANSAC + ICP {reg_['fpfh_s']:.2f} s | "
               f"{v['ratio']:.2f} | — |" for n, v in r.get("register_other_seeds", {}).items()),
             *_other_radii_rows(r),
             f"| `compute_graphite_feature`, all {drop['points']} points at 2.5 cm | {drop['graphite_per_s']:.0f} /s | "
             f"`compute_fpfh_feature` {drop['fpfh_per_s']:.0f} /s (5 voxels) | {drop['ratio']:.3f} | — |",
             *([f"| `compute_graphite_feature`, against FPFH at {BEST_FPFH_RADIUS} m, max_nn {BEST_FPFH_MAX_NN} | "
                f"{drop['graphite_per_s']:.0f} /s | `compute_fpfh_feature` {drop['fpfh_best_radius_per_s']:.0f} /s | "
                f"{drop['best_radius_ratio']:.3f} | >= 0.5 |"] if "fpfh_best_radius_per_s" in drop else []),
             f"| `register`, one core busy (default: {busy['threads']} threads) | {busy['busy_s']:.2f} s | quiet "
             f"{busy['quiet_s']:.2f} s | {busy['ratio']:.2f}x | <= 2x |",
             f"| `register`, one core busy, every core (`num_threads={r['cores']}`) | {busy['busy_every_core_s']:.2f} s | "
             f"quiet {busy['quiet_s']:.2f} s | {busy['every_core_ratio']:.2f}x | — |", "",
             "| stage (s) | Graphite | FPFH |", "| --- | --- | --- |"]
    g, f = r["stages"]["graphite"], r["stages"]["fpfh"]
    stages = [k for k in g if k != "first_pass_accepted"] + [k for k in f if k not in g]
    lines += [f"| {k} | {g.get(k, 0.0):.3f} | {f.get(k, 0.0):.3f} |" for k in stages if k != "total"]
    lines.append(f"| total | {g['total']:.3f} | {f['total']:.3f} |")
    if "first_pass_accepted" in g:
        lines += ["", f"The cascade's first pass {'settled' if g['first_pass_accepted'] else 'did not settle'} the pair."]
    return "\n".join(lines)


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    ap = argparse.ArgumentParser(prog=prog or "python -m graphite_bench.speed", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cloud", default=str(DEFAULT_CLOUD))
    ap.add_argument("--voxel", type=float, default=0.025)
    ap.add_argument("--seeds", type=int, default=5000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--weights", default=None, help="a bundled model's name or a weights file (default: the default model)")
    ap.add_argument("--json", default=None)
    ap.add_argument("--radius-voxels", type=float, nargs="+", default=[None], metavar="R",
                    help="Graphite patch radii timed with keypoints, in voxels (default: the model's own)")
    ap.add_argument("--profile", action="store_true", help="also print where Graphite's time goes (the model's radius)")
    ap.add_argument("--register-radii", nargs="+", default=["1"], metavar="S[,S...]",
                    help="--ratios: also time register at these patch radii, comma-separated multiples of the "
                         "model's (default: 1, one radius)")
    ap.add_argument("--ratios", action="store_true",
                    help="only the speed ratios against Open3D and the register stages, for --weights (default: the default model)")
    args = ap.parse_args(argv)
    if args.ratios:
        import graphite_features as gf
        from graphite_features.errors import InvalidArgumentError

        from .cli import parse_scales

        try:
            other = tuple(parse_scales(text, "--register-radii") for text in args.register_radii)
        except InvalidArgumentError as error:
            ap.error(str(error))
        r = speed_ratios(DATA, args.repeats, extractor=gf.GraphiteExtractor(weights=args.weights), other_radius_scales=other)
        print(ratios_markdown(r))
        if args.json:
            Path(args.json).write_text(json.dumps(r, indent=2))
        return 0
    import open3d as o3d
    import torch

    print(f"machine: {platform.processor() or platform.machine()}, {mp.cpu_count()} cores; torch {torch.__version__} "
          f"({torch.get_num_threads()} threads), open3d {o3d.__version__}")
    rows = [measure("fpfh", args.cloud, args.voxel, args.seeds, args.repeats, args.weights)]
    rows += [measure("graphite", args.cloud, args.voxel, args.seeds, args.repeats, args.weights, radius_voxels=rv)
             for rv in args.radius_voxels]
    rows.append(measure("graphite", args.cloud, args.voxel, args.seeds, args.repeats, args.weights, keypoints=False))
    print(f"cloud {Path(args.cloud).name} at {args.voxel} m: {rows[0]['points']} points, {rows[0]['seeds']} seeds")
    print(f"{'method':18s} {'best s':>8s} {'median s':>9s} {'desc/s':>10s} {'peak RSS MiB':>13s} {'+RSS MiB':>9s}")
    for r in rows:
        print(f"{r['method']:18s} {r['best_s']:8.3f} {r['median_s']:9.3f} {r['descriptors_per_s']:10.0f} "
              f"{r['peak_rss_mib']:13.0f} {r['rss_increase_mib']:9.0f}")
    ratio = {r["method"]: r["descriptors_per_s"] / rows[0]["descriptors_per_s"] for r in rows[1:]}
    for name, value in ratio.items():
        print(f"{name} / FPFH descriptor rate: {value:.3f}")
    if args.profile:
        print_profile(args.cloud, args.voxel, args.seeds, args.weights)
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "ratio": ratio}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
