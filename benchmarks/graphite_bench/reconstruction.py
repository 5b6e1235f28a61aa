"""The reconstruction benchmark: every scan of a validation scene into one frame, scored on the official pairs.

Scenes (validation only, never tuned on): the three indoor 3DMatch scenes (all their fragments at
2.5 cm, each fragment in its first camera's frame, so the sensor is at (0, 0, 0) in every fragment)
and the two ETH scenes (all their scans at 5 cm, each in its scanner's frame: sensor (0, 0, 0)).

Methods, each on the whole scene from scratch (its output folder emptied first, so the wall time
is a first run's):

* ``graphite``: ``graphite_features.reconstruct(scans, voxel, viewpoint=(0, 0, 0))`` with the default
  model indoors and ``graphite-outdoor`` on ETH;
* ``reconstruct, FPFH``: the same pipeline with ``features="fpfh"``;
* ``Open3D multiway, FPFH``: Open3D's multiway-registration recipe on the same candidate pairs as
  ``graphite`` tried: the tutorial's FPFH of every point (normals 2 v / 30, FPFH 5 v / 100, normals
  facing the sensor), each pair by Open3D's global registration and ICP
  (:mod:`graphite_bench.plain_pipeline`: RANSAC on feature matching, or ``pairwise="fgr"``: Fast
  Global Registration at 0.5 v, the tutorial's), then the pose graph as the tutorial builds it:
  consecutive scans' edges certain, the others uncertain, information from the clouds at 1.5 v,
  initial poses along the odometry chain, ``global_optimization`` (Levenberg-Marquardt, line
  process, ``edge_prune_threshold`` 0.25, ``preference_loop_closure`` 1, reference node 0).

Scoring. For a listed pair ``i j`` of ``gt.log`` (the 4x4 maps scan j into scan i's frame), the
relative pose from the solved poses is ``inv(P_i) @ P_j``; it is right when RRE < 15 deg and RTE
< 0.3 m (strict: 5 deg and 0.1 m). A pair whose scans ended in different components counts as
wrong. Reported per scene and list: the share of pairs right (and strict), the share of the scans
in the largest component, the number of components, pairs tried (registered), wall time.
``evaluate`` is the Python entry point; ``graphite bench --parts reconstruct`` runs it.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import shutil
import time
import warnings
from collections import OrderedDict
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import open3d as o3d

import graphite_features
from graphite_features.errors import GraphiteWarning, InvalidArgumentError
from graphite_features.io.conversion import PointSet, to_legacy_point_cloud
from graphite_features.metrics import SUCCESS_RRE_DEG as RRE_DEG
from graphite_features.metrics import SUCCESS_RTE as RTE
from graphite_features.metrics import relative_pose_errors
from graphite_features.multiway.graph import global_optimization
from graphite_features.pipeline import refine_icp, reproducible_open3d

from .eth import STRICT_RRE_DEG, STRICT_RTE
from .plain_pipeline import ICP_DISTANCE_VOXELS, register_tutorial_described, tutorial_fpfh
from .realscan import _json_default, machine_line, pct
from .threedmatch import SCANS, read_gt_log

reg = o3d.pipelines.registration

#: Indoor scenes and their pair lists; outdoor scenes and theirs.
INDOOR = ("3dmatch_home_at", "3dmatch_hotel_umd1", "3dmatch_redkitchen")
INDOOR_LISTS = ("3DMatch", "3DLoMatch")
OUTDOOR = ("eth_gazebo_summer", "eth_wood_autumn")
OUTDOOR_LISTS = ("ETH",)
VOXEL = {"indoor": 0.025, "outdoor": 0.05}
FEATURES = {"indoor": "graphite", "outdoor": "graphite-outdoor"}
SENSOR = (0.0, 0.0, 0.0)
#: The tutorial's Fast Global Registration distance, in voxels.
FGR_DISTANCE_VOXELS = 0.5
#: Information matrices and the pose graph's correspondence distance, in voxels (the tutorial's 1.5 v).
INFORMATION_VOXELS = 1.5
METHODS = ("graphite", "fpfh", "open3d")
#: ``quick``: redkitchen's first fragments only, and the tutorial's pairs by FGR.
QUICK_SCANS = 8


def scene_files(data: str | os.PathLike, scene: str) -> list[Path]:
    """The scene's scans ``cloud_bin_N.npy`` in their number's order (capture order)."""
    folder = Path(data) / SCANS / scene
    files = sorted(folder.glob("cloud_bin_*.npy"), key=lambda p: int(p.stem.rsplit("_", 1)[1]))
    if not files:
        raise InvalidArgumentError(f"no cloud_bin_N.npy under {str(folder)!r}: pass the shared data folder as data")
    return files


def pair_lists(data: str | os.PathLike, scene: str, count: int) -> dict[str, list[tuple[int, int, np.ndarray]]]:
    """The scene's official lists: name -> ``(i, j, T)`` with T mapping scan j into scan i, both below ``count``."""
    names = OUTDOOR_LISTS if scene.startswith("eth_") else INDOOR_LISTS
    return {n: [(i, j, T) for i, j, T in read_gt_log(Path(data) / SCANS / scene / n / "gt.log") if i < count and j < count]
            for n in names}


def score(poses: Sequence[np.ndarray | None], components: Sequence[int | None], pairs: Sequence[tuple[int, int, np.ndarray]]) -> dict:
    """The share of listed pairs (i, j, T: j into i) whose relative pose ``inv(P_i) @ P_j`` from the solved poses is right.

    Returns ``pairs``, ``right`` (RRE < 15 deg, RTE < 0.3) and ``strict`` (5 deg, 0.1); a pair across
    components (or with a scan left out) is wrong.
    """
    right = strict = 0
    for i, j, T in pairs:
        if components[i] is None or components[i] != components[j]:
            continue
        rre, rte = relative_pose_errors(np.linalg.inv(poses[i]) @ poses[j], T)
        right += bool(rre < RRE_DEG and rte < RTE)
        strict += bool(rre < STRICT_RRE_DEG and rte < STRICT_RTE)
    n = len(pairs)
    return {"pairs": n, "right": right / n if n else None, "strict": strict / n if n else None}


def component_figures(components: Sequence[int | None]) -> dict:
    """``largest_share`` (of all the scans) and ``components`` (how many)."""
    placed = [c for c in components if c is not None]
    sizes = np.bincount(placed) if placed else np.zeros(1, dtype=int)
    return {"largest_share": float(sizes.max() / len(components)), "components": int(len(sizes)) if placed else 0}


# --------------------------------------------------------------------------- Open3D's multiway recipe

_loaded: OrderedDict[str, tuple] = OrderedDict()


def _load_tutorial(path: str) -> tuple[PointSet, np.ndarray]:
    """A scan's prepared cloud and (N, 33) FPFH written by :func:`_tutorial_scan`, the last few kept loaded."""
    if path not in _loaded:
        with np.load(path) as z:
            ps = PointSet(z["points"].astype(np.float64), z["normals"].astype(np.float64))
            fpfh = z["fpfh"].astype(np.float64)
        _loaded[path] = (ps, fpfh)
        while len(_loaded) > 8:
            _loaded.popitem(last=False)
    return _loaded[path]


def _tutorial_scan(source: str, target: str, voxel: float) -> None:
    """The tutorial's preparation and FPFH of every point of one scan, written to ``target`` (.npz), on a worker."""
    o3d.utility.set_max_threads(1)
    method = tutorial_fpfh(voxel, SENSOR)
    raw = np.load(source).astype(np.float64)
    ps = method.prepare(raw)
    fpfh = method.describe(raw, np.arange(len(ps.points)))
    np.savez(target, points=ps.points.astype(np.float32), normals=ps.normals.astype(np.float32), fpfh=fpfh.astype(np.float32))


def _tutorial_pair(source: str, target: str, voxel: float, pairwise: str, seed: int) -> tuple[list, list]:
    """One pair of the recipe on a worker: (4x4 pose as a list, 6x6 information as a list)."""
    o3d.utility.set_max_threads(1)
    (src, fs), (tgt, ft) = _load_tutorial(source), _load_tutorial(target)
    if pairwise == "ransac":
        result = register_tutorial_described(src, tgt, fs, ft, voxel, seed=seed)
    else:
        a, b = to_legacy_point_cloud(src.points, src.normals), to_legacy_point_cloud(tgt.points, tgt.normals)
        f1, f2 = reg.Feature(), reg.Feature()
        f1.data, f2.data = fs.T, ft.T
        with reproducible_open3d(seed):
            coarse = reg.registration_fgr_based_on_feature_matching(
                a, b, f1, f2, reg.FastGlobalRegistrationOption(maximum_correspondence_distance=FGR_DISTANCE_VOXELS * voxel))
        result = refine_icp(a, b, coarse.transformation, ICP_DISTANCE_VOXELS * voxel, seed=seed)
    T = np.asarray(result.transformation)
    info = reg.get_information_matrix_from_point_clouds(to_legacy_point_cloud(src.points), to_legacy_point_cloud(tgt.points),
                                                        INFORMATION_VOXELS * voxel, T)
    return T.tolist(), np.asarray(info).tolist()


def open3d_multiway(files: Sequence[Path], candidates: Sequence[tuple[int, int]], voxel: float, folder: Path, *, pairwise: str = "ransac",
                    workers: int = 2, seed: int = 0, log: Callable[[str], None] = print) -> dict:
    """Open3D's multiway-registration recipe with FPFH on the given pairs (i < j; i is the source).

    Returns ``poses`` (N, 4, 4) into scan 0's frame, ``components`` (all 0: the odometry edges join
    every scan), ``pairs`` and ``seconds`` (FPFH, pairs, pose graph, total).
    """
    t0 = time.perf_counter()
    folder.mkdir(parents=True, exist_ok=True)
    cached = [str(folder / f"{k}.npz") for k in range(len(files))]
    pairs = sorted(set(candidates) | {(k, k + 1) for k in range(len(files) - 1)})  # the recipe's odometry edges are always there
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        list(pool.map(_tutorial_scan, map(str, files), cached, [voxel] * len(files)))
        t_fpfh = time.perf_counter() - t0
        t1 = time.perf_counter()
        results = list(pool.map(_tutorial_pair, [cached[i] for i, _ in pairs], [cached[j] for _, j in pairs],
                                [voxel] * len(pairs), [pairwise] * len(pairs), [seed] * len(pairs), chunksize=4))
    t_pairs = time.perf_counter() - t1
    t2 = time.perf_counter()
    graph = reg.PoseGraph()
    odometry = np.eye(4)
    graph.nodes.append(reg.PoseGraphNode(odometry))
    by_pair = dict(zip(pairs, results))
    for k in range(len(files) - 1):  # the tutorial's initial poses: the odometry chain
        odometry = np.asarray(by_pair[k, k + 1][0]) @ odometry
        graph.nodes.append(reg.PoseGraphNode(np.linalg.inv(odometry)))
    for (i, j), (T, info) in by_pair.items():
        graph.edges.append(reg.PoseGraphEdge(i, j, np.asarray(T), np.asarray(info), uncertain=j != i + 1))
    option = reg.GlobalOptimizationOption(max_correspondence_distance=INFORMATION_VOXELS * voxel, edge_prune_threshold=0.25,
                                          preference_loop_closure=1.0, reference_node=0)
    global_optimization(graph, option)
    poses = np.stack([np.asarray(n.pose) for n in graph.nodes])
    poses = np.linalg.inv(poses[0]) @ poses
    return {"poses": poses, "components": [0] * len(files), "pairs": len(pairs),
            "seconds": {"fpfh": t_fpfh, "pairs": t_pairs, "pose graph": time.perf_counter() - t2, "total": time.perf_counter() - t0}}


# --------------------------------------------------------------------------- the benchmark

def evaluate(data: str | os.PathLike = "../shared/data", out: str | os.PathLike = "bench_results", *, scenes: Sequence[str] | None = None,
             methods: Sequence[str] = METHODS, open3d_pairwise: dict | None = None, workers: int = 2, quick: bool = False,
             progress: bool = True, log: Callable[[str], None] = print, command: str | None = None, weights=None) -> dict:
    """Reconstruct every validation scene with each method and score it on the official pair lists.

    Args:
        data: the shared data folder. out: where ``reconstruct.md``, ``reconstruct.json`` and each run's folder go.
        scenes: scene folder names (default: the three indoor and the two ETH scenes found).
        methods: any of "graphite", "fpfh", "open3d".
        open3d_pairwise: the recipe's pairwise step per kind, {"indoor": "ransac", "outdoor": "fgr"} by default:
            Open3D's RANSAC scores each hypothesis on every point, about 10 minutes a 5 cm ETH pair on one core.
        workers: worker processes for every method. quick: redkitchen's first fragments only (FGR pairs).
        weights: the indoor Graphite model (None: the default); ETH always uses graphite-outdoor.

    Returns:
        dict with ``scenes`` (scene -> method -> figures), ``mean`` (kind -> method -> figures averaged
        over the scenes), ``settings``, ``machine``, ``wall_s``.
    """
    t_start = time.perf_counter()
    unknown = set(methods) - set(METHODS)
    if unknown or not methods:
        raise InvalidArgumentError(f"methods must be a non-empty subset of {METHODS}, got {list(methods)}")
    if "open3d" in methods and "graphite" not in methods:
        raise InvalidArgumentError("the open3d method registers the pairs graphite reconstruct tried: include graphite in methods")
    methods = [m for m in METHODS if m in methods]  # graphite first: its pairs are the recipe's
    root = Path(data) / SCANS
    found = [s for s in INDOOR + OUTDOOR if (root / s).is_dir()]
    scenes = list(scenes or (["3dmatch_redkitchen"] if quick else found))
    missing = [s for s in scenes if s not in INDOOR + OUTDOOR or not (root / s).is_dir()]
    if missing:
        raise InvalidArgumentError(f"unknown or missing scenes {missing} under {str(root)!r} (known: {list(INDOOR + OUTDOOR)})")
    pairwise = {"indoor": "fgr" if quick else "ransac", "outdoor": "fgr", **(open3d_pairwise or {})}
    out = Path(out)
    results: dict[str, dict] = {}
    log(f"reconstruct: {len(scenes)} scenes ({', '.join(scenes)}), methods {', '.join(methods)}, {workers} workers; {machine_line()}")
    for scene in scenes:
        kind = "outdoor" if scene.startswith("eth_") else "indoor"
        files = scene_files(data, scene)[:QUICK_SCANS if quick else None]
        lists = pair_lists(data, scene, len(files))
        voxel = VOXEL[kind]
        per: dict[str, dict] = {}
        tried: list[tuple[int, int]] = []
        for method in methods:
            folder = out / "reconstruct" / scene / method
            shutil.rmtree(folder, ignore_errors=True)  # a first run's wall time, not a cached rerun's
            load = os.getloadavg()[0]
            if method == "open3d":
                r = open3d_multiway(files, tried, voxel, folder, pairwise=pairwise[kind], workers=workers, log=log)
                fig = {"pairs_tried": r["pairs"], "wall_s": r["seconds"]["total"], "seconds": r["seconds"], "pairwise": pairwise[kind],
                       **component_figures(r["components"])}
                poses, comps = list(r["poses"]), r["components"]
            else:
                features = "fpfh" if method == "fpfh" else (FEATURES[kind] if kind == "outdoor" or weights is None else weights)
                t0 = time.perf_counter()
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", GraphiteWarning)
                    rec = graphite_features.reconstruct([str(f) for f in files], voxel, viewpoint=SENSOR, features=features, out_dir=folder,
                                                        workers=workers, progress=progress)
                wall = time.perf_counter() - t0
                fig = {"pairs_tried": len(rec.pairs), "edges": sum(p.verdict == "kept" for p in rec.pairs), "wall_s": wall,
                       "seconds": rec.seconds, "features": features, **component_figures(rec.components),
                       "median_pair_s": float(np.median(rec.pair_seconds)) if rec.pair_seconds else None,
                       "median_scan_s": float(np.median(rec.scan_seconds)) if rec.scan_seconds else None}
                poses, comps = rec.poses, rec.components
                if method == "graphite":
                    tried = [(p.source, p.target) for p in rec.pairs]
            fig["load_start"], fig["load_end"] = load, os.getloadavg()[0]
            for name, pairs in lists.items():
                fig[name] = score(poses, comps, pairs)
            per[method] = fig
            log(f"{scene} {method:8s}: " + ", ".join(f"{n} {pct(fig[n]['right'])} % ({pct(fig[n]['strict'])} strict)" for n in lists)
                + f", largest component {pct(fig['largest_share'])} %, {fig['pairs_tried']} pairs, {fig['wall_s']:.0f} s")
        results[scene] = {"scans": len(files), "voxel": voxel, "methods": per}
    mean = {}
    for kind, names in (("indoor", INDOOR_LISTS), ("outdoor", OUTDOOR_LISTS)):
        chosen = [s for s in scenes if (s.startswith("eth_")) == (kind == "outdoor")]
        if not chosen:
            continue
        mean[kind] = {m: {**{n: {"right": float(np.mean([results[s]["methods"][m][n]["right"] for s in chosen])),
                                  "strict": float(np.mean([results[s]["methods"][m][n]["strict"] for s in chosen]))} for n in names},
                          "largest_share": float(np.mean([results[s]["methods"][m]["largest_share"] for s in chosen])),
                          "all_connected": all(results[s]["methods"][m]["components"] == 1 for s in chosen)}
                      for m in methods}
    result = {"scenes": results, "mean": mean, "machine": machine_line(), "wall_s": time.perf_counter() - t_start,
              "settings": {"data": str(root), "scenes": scenes, "methods": list(methods), "workers": workers, "quick": quick,
                           "open3d_pairwise": pairwise, "command": command, "graphite_features": graphite_features.__version__}}
    out.mkdir(parents=True, exist_ok=True)
    (out / "reconstruct.json").write_text(json.dumps(result, indent=1, default=_json_default))
    (out / "reconstruct.md").write_text(markdown(result))
    return result


LABELS = {"graphite": "graphite reconstruct", "fpfh": "reconstruct, FPFH", "open3d": "Open3D multiway, FPFH"}


def markdown(result: dict) -> str:
    """The per-scene table and the means, with the protocol, the command and the machine."""
    s = result["settings"]
    lines = [f"Every scan of each scene into one frame, from scratch; a listed pair is right when the relative pose from the "
             f"solved poses has RRE < {RRE_DEG:g} deg and RTE < {RTE:g} m (strict: {STRICT_RRE_DEG:g} deg, {STRICT_RTE:g} m); a pair "
             f"across components is wrong. Open3D's recipe registers the pairs graphite reconstruct tried (plus the odometry "
             f"pairs) by {s['open3d_pairwise']['indoor']} indoors and {s['open3d_pairwise']['outdoor']} on ETH. {s['workers']} worker "
             f"processes. Command: `{s['command'] or 'graphite_bench.reconstruction.evaluate(...)'}`; wall time "
             f"{result['wall_s']:.0f} s; graphite_features {s['graphite_features']}; {result['machine']}.", "",
             "| scene | scans | method | 3DMatch / ETH right % | strict % | 3DLoMatch right % | strict % | largest component % | "
             "components | pairs tried | wall s | load |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for scene, r in result["scenes"].items():
        for m, f in r["methods"].items():
            first = f.get("3DMatch", f.get("ETH"))
            lo = f.get("3DLoMatch")
            lines.append(f"| {scene} | {r['scans']} | {LABELS[m]} | {pct(first['right'])} | {pct(first['strict'])} | "
                         f"{pct(lo['right']) if lo else '—'} | {pct(lo['strict']) if lo else '—'} | {pct(f['largest_share'])} | "
                         f"{f['components']} | {f['pairs_tried']} | {f['wall_s']:.0f} | {f['load_start']:.1f}-{f['load_end']:.1f} |")
    for kind, methods in result["mean"].items():
        lines += ["", f"Mean over the {kind} scenes:", "", "| method | " + " | ".join(
            f"{n} right % | {n} strict %" for n in next(iter(methods.values())) if n not in ("largest_share", "all_connected"))
            + " | largest component % | every scan in one component |",
            "|---|" + "---|" * (2 * (len(next(iter(methods.values()))) - 2) + 2)]
        for m, f in methods.items():
            cells = [f"{pct(v['right'])} | {pct(v['strict'])}" for n, v in f.items() if n not in ("largest_share", "all_connected")]
            lines.append(f"| {LABELS[m]} | " + " | ".join(cells) + f" | {pct(f['largest_share'])} | {'yes' if f['all_connected'] else 'no'} |")
    return "\n".join(lines) + "\n"
