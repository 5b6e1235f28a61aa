"""Descriptor throughput and peak memory: Graphite vs Open3D FPFH, in one run, on one cloud.

Default case (issue 2): ../shared/data/scans/3dmatch_fragments/cloud_bin_0.ply voxelised at
2.5 cm, 5000 farthest-point seeds, Graphite patches of 225 points within 6 voxels (0.15 m, the
3DMatch convention) and 10 voxels (0.25 m, the default), FPFH with
radius 0.125 m (5 voxels) and max_nn 100 at the same 5000 points. Normals are estimated once,
before timing, for both. Each method runs in its own process so its peak memory is its own.
Graphite is timed twice at 10 voxels: with keypoints and scores (``describe``) and descriptors
only (``describe(keypoints=False)``, what ``compute_graphite_feature`` and seed-anchored
``register`` run). Speed does not depend on the weight values, so a seeded random network is
timed unless --weights is given. ``--profile`` also prints where Graphite's time goes (the
extractor's torch.profiler labels: neighbour gather, LRF + features, graph building, network).

    python benchmarks/bench_speed.py [--cloud PLY] [--voxel 0.025] [--seeds 5000] [--repeats 3] [--profile]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import platform
import resource
import sys
import time
from pathlib import Path

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"  # beside a checkout of the repository
DEFAULT_CLOUD = DATA / "scans" / "3dmatch_fragments" / "cloud_bin_0.ply"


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


def _run(method: str, cloud: str, voxel: float, seeds: int, repeats: int, weights, threads, queue, radius_voxels=10.0,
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

        torch.manual_seed(0)
        net = gf.GraphiteNet() if weights is None else weights
        ext = gf.GraphiteExtractor(weights=net, patch_radius=radius_voxels * voxel, patch_size=225)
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
    name = "fpfh" if method == "fpfh" else f"graphite R={radius_voxels:g}v" + ("" if keypoints else " desc-only")
    queue.put({"method": name, "points": len(pts), "seeds": len(seed_idx), "best_s": min(times),
               "median_s": sorted(times)[len(times) // 2], "peak_rss_mib": peak / 1024, "rss_increase_mib": (peak - base) / 1024})


def measure(method: str, cloud: str, voxel: float, seeds: int, repeats: int = 3, weights=None, threads=None,
            radius_voxels: float = 10.0, keypoints: bool = True) -> dict:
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
    """Time the extractor's labelled stages (torch.profiler record_function blocks) at 10 voxels."""
    import numpy as np
    import torch
    from torch.profiler import profile

    import graphite_features as gf
    from graphite_features.io.conversion import PointSet

    down, pts, seed_idx = _prepare(cloud, voxel, seeds)
    torch.manual_seed(0)
    ext = gf.GraphiteExtractor(weights=gf.GraphiteNet() if weights is None else weights, patch_radius=10 * voxel)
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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cloud", default=str(DEFAULT_CLOUD))
    ap.add_argument("--voxel", type=float, default=0.025)
    ap.add_argument("--seeds", type=int, default=5000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--weights", default=None, help="weights file (default: seeded random network; speed is the same)")
    ap.add_argument("--json", default=None)
    ap.add_argument("--profile", action="store_true", help="also print where Graphite's time goes (10 voxels)")
    args = ap.parse_args(argv)
    import open3d as o3d
    import torch

    print(f"machine: {platform.processor() or platform.machine()}, {mp.cpu_count()} cores; torch {torch.__version__} "
          f"({torch.get_num_threads()} threads), open3d {o3d.__version__}")
    rows = [measure("fpfh", args.cloud, args.voxel, args.seeds, args.repeats, args.weights)]
    rows += [measure("graphite", args.cloud, args.voxel, args.seeds, args.repeats, args.weights, radius_voxels=rv)
             for rv in (6.0, 10.0)]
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
