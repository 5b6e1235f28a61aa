"""The outdoor ETH benchmark: ``register``'s own recall and feature matching in the overlap (validation only).

Data: ``scans/eth_gazebo_summer`` and ``scans/eth_wood_autumn`` (never trained on), 32 Hokuyo laser
scans each at 5 cm (``cloud_bin_N.npy``) and the pair list ``ETH/gt.log``, whose record ``i j n``
and 4x4 matrix maps scan j into scan i: scan j is the source, scan i the target (184 and 115
pairs). Each scan is in its scanner's frame, but the laser is not quite at the origin: rays to the
points pass by the other points most freely from about 0.25 m above the origin (x and y within
0.1 m), more freely than from 0.75 m beside, above or below that point (``tests/test_bench_eth.py``).
The sensor told to both methods is (0, 0, 0) by default (``register``'s ``viewpoint``: Graphite's
patch frames and FPFH's normals face it); against (0, 0, 0.25) that turns 1-2 % of gazebo_summer's
normals and 11-14 % of wood_autumn's (whose ground lies near the origin's height) the other way.
``viewpoint=(0, 0, 0.25)`` (``--sensor-position 0 0 0.25``) gives the laser's place instead.

Every distance is a multiple of the voxel v (default 5 cm; ``register``'s own radii follow its
``voxel_size``), so the benchmark runs unchanged at 10 cm or at 30 cm (KITTI-like): each scan is
first prepared as ``register`` prepares it (``prepare_cloud``: voxel downsampling, normals within
2 v), which at 5 cm keeps the scans as they are.

Registration recall (RR): ``register(source, target, voxel_size=v, viewpoint=(0, 0, 0), seed=0)``
on every pair, for Graphite (the default model, or each ``weights``) and for FPFH through the same
stages at each swept radius: ``RegistrationConfig(fpfh_radius_factor=f, fpfh_max_nn=100 (f / 5)^2)``,
the cap growing with the area of the search disc so that it binds as the tutorial's 100 does at
5 voxels (where the row is ``register(features="fpfh")`` itself). Poses come from the stages of
:mod:`graphite_bench.register_stages` with each cloud's description cached; they equal ``register``'s.
Beside them, Open3D's tutorial pipeline (:mod:`graphite_bench.plain_pipeline`, normals facing
the same sensor) on a seeded subset of ``plain_pairs`` pairs per scene: its RANSAC scores every
hypothesis on every point, about 10 minutes a 5 cm pair on one busy core. Success: RRE < 15 deg
and RTE < 0.3 m (in metres at every voxel); "strict" adds RRE < 5 deg and RTE < 0.1 m. Time per
pair is what one ``register`` call costs on one thread: each cloud's preparation, seeds and
description as first measured (a cached description keeps its first timing) plus the pair's
matching, filter, RANSAC and ICP.

Feature matching (FMR, IR), the protocol and why. Each prepared scan gets ``num_keypoints`` (5000)
random keypoints (``default_rng((0, N))`` for scan N), the same for every method, described once
with the descriptors ``register`` uses (Graphite: its extractor at v; FPFH: each swept radius). In
a pair, only the keypoints in the overlap are scored: the source keypoints whose ground-truth image
lies within tau1 of a target point, and the target keypoints that lie within tau1 of a moved
source point. Each such source keypoint is matched to the nearest of those target keypoints in
descriptor space (plain, and the mutual subset); a match is an inlier when the ground truth brings
it within tau1 = 2 v (0.1 m at 5 cm, the field's tau1); FMR is the share of pairs with an inlier
ratio >= tau2 = 0.05. Why: ETH pairs overlap in part and the scans reach 15 m, so a keypoint drawn
over the whole scan often has no counterpart; scored over whole scans the inlier ratio mixes the
descriptor with each pair's overlap, and FMR at tau2 = 0.05 mostly with it. In the overlap a right
answer exists for every scored keypoint, as for 3DMatch's mostly overlapping fragments. tau1 is
in voxels because the scans' spacing is: at 10-15 m the Hokuyo's neighbouring points lie 1-2 voxels
apart, and a fixed 0.1 m would fall below a 10 cm or 30 cm voxel. Random keypoints on two scans
rarely coincide, so each pair also records the keypoint ceiling: the inlier ratio a perfect
descriptor would reach from these keypoints. For comparison with the field's ETH tables (SpinNet,
3DSmoothNet: keypoints over whole scans, mutual matches, tau1 0.1 m, tau2 0.05; FPFH 22.1 %,
SpinNet 92.8 % on their keypoints), "FMR all (mutual)" scores every keypoint of both scans with
mutual matches.

Every figure is reported per scene and as the mean over the scenes (times: over all pairs).
``evaluate`` is the Python entry point; ``graphite bench --parts eth`` runs it.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
from tqdm import tqdm

import graphite_features
from graphite_features.config import RegistrationConfig
from graphite_features.errors import InvalidArgumentError, check_positive, check_viewpoint
from graphite_features.registration import register_described
from graphite_features.threads import limit_threads

from .descriptors import DescriptorCache
from .overlap import keypoint_ceiling, overlap_keypoints, overlap_share
from .pair_protocol import Thresholds, match_pair, pose_errors, summarize
from .plain_pipeline import register_tutorial_described, tutorial_fpfh
from .realscan import Pair, _job_runner, _run_jobs, draw_keypoints, machine_line, pct, worker_context, write_outputs
from .register_stages import StageMethod, check_method_labels, fpfh_config
from .threedmatch import SCANS, model_label, scene_mean, scene_pairs

SCENES = ("eth_gazebo_summer", "eth_wood_autumn")
PAIR_LIST = "ETH"
VOXEL = 0.05
#: FPFH radii swept, in voxels; each one's neighbour cap is :func:`fpfh_max_nn`.
FPFH_RADII_VOXELS = (5.0, 8.0, 12.0)
NUM_KEYPOINTS = 5000
KEYPOINT_SEED = 0
#: tau1 (inlier and overlap distance) in voxels; tau2.
TAU1_VOXELS = 2.0
TAU2 = 0.05
#: Pairs per scene registered by Open3D's tutorial pipeline (a seeded subset).
PLAIN_PAIRS = 3
#: Seed of the pair subsets: ``PAIR_SEED`` draws ``max_pairs`` (as for 3DMatch), ``PAIR_SEED + 1`` the tutorial's pairs.
PAIR_SEED = 0
#: ``register``'s seed.
SEED = 0
SENSOR = (0.0, 0.0, 0.0)
#: The stricter success rule reported beside the benchmark's.
STRICT_RRE_DEG, STRICT_RTE = 5.0, 0.1
#: ``quick``: the first pairs of each scene's list, at a coarse voxel (unless one is given), fewer keypoints and radii.
QUICK = {"pairs": 2, "voxel": 0.15, "num_keypoints": 1000, "fpfh_radii_voxels": (5.0, 8.0), "plain_pairs": 1}
TUTORIAL = "open3d tutorial"
CSV_FIELDS = ("benchmark", "group", "pair", "overlap", "method", "inlier_ratio", "inlier_ratio_mutual", "matches", "matches_mutual",
              "inlier_ratio_all_mutual", "ceiling", "rre", "rte", "success", "seconds")
#: Per-pair figures averaged over pairs and scenes besides pair_protocol.summarize's.
EXTRA = ("fmr_all_mutual", "inlier_ratio_all_mutual", "ceiling", "rr_strict", "overlap")


def fpfh_max_nn(radius_voxels: float) -> int:
    """FPFH's neighbour cap at a radius in voxels: 100 at 5 voxels (the tutorial's), growing with the disc's area."""
    return int(round(100 * (radius_voxels / 5.0) ** 2))


def find_scenes(data: str | os.PathLike) -> list[str]:
    """The ETH scene folders under ``data/scans`` (``eth_*`` with ``ETH/gt.log``), sorted."""
    root = Path(data) / SCANS
    if not root.is_dir():
        return []
    return sorted(d.name for d in root.iterdir() if d.name.startswith("eth_") and (d / PAIR_LIST / "gt.log").is_file())


def _cloud_number(cloud_id: str) -> int:
    return int(cloud_id.rsplit("_", 1)[1])


def subset(pairs: Sequence[Pair], count: int | None, seed: int) -> list[Pair]:
    """At most ``count`` of ``pairs`` (all when None), drawn with ``default_rng(seed)``, in their order."""
    if count is None or count >= len(pairs):
        return list(pairs)
    chosen = np.sort(np.random.default_rng(seed).choice(len(pairs), count, replace=False))
    return [pairs[k] for k in chosen]


def graphite_methods(weights, voxel: float, viewpoint, without_cascade: bool = False) -> list[StageMethod]:
    """One :class:`StageMethod` per model (None: the default model), labelled "graphite" when alone; with
    ``without_cascade`` each model also with the cascade off (``RegistrationConfig(cascade=False)``), labelled
    "... no cascade", on the same descriptors."""
    models = list(weights) if isinstance(weights, (list, tuple)) else [weights]
    labels = ["graphite"] if len(models) == 1 else [f"graphite {model_label(w)}" for w in models]
    methods = [StageMethod("graphite" if w is None else w, voxel, None, viewpoint, label) for w, label in zip(models, labels)]
    if without_cascade:
        methods += [StageMethod("graphite" if w is None else w, voxel, RegistrationConfig(cascade=False), viewpoint,
                                f"{label} no cascade") for w, label in zip(models, labels)]
    return methods


def fpfh_methods(radii_voxels: Sequence[float], voxel: float, viewpoint) -> list[StageMethod]:
    """``register(features="fpfh")`` at each radius in voxels (neighbour cap :func:`fpfh_max_nn`)."""
    return [StageMethod("fpfh", voxel, fpfh_config(f, fpfh_max_nn(f)), viewpoint, f"fpfh {f:g} v") for f in radii_voxels]


def evaluate(weights=None, data: str | os.PathLike = "../shared/data", out: str | os.PathLike | None = None, quick: bool = False, *,
             voxel: float | None = None, scenes: Sequence[str] | None = None, fpfh_radii_voxels: Sequence[float] | None = None,
             num_keypoints: int | None = None, max_pairs: int | None = None, plain_pairs: int | None = None,
             viewpoint: Sequence[float] | None = SENSOR, cache: str | os.PathLike | None = "default", workers: int = 1,
             progress: bool = True, log: Callable[[str], None] = print, seed: int = SEED, command: str | None = None,
             without_cascade: bool = False) -> dict:
    """Registration recall and feature matching of Graphite, the FPFH sweep and Open3D's tutorial on the ETH scenes.

    Args:
        weights: a model name or weights file, None for the default model, or a list of them.
        data: the shared data folder (holding ``scans/eth_*``).
        out: folder for ``eth_pairs.csv``, ``eth.json`` and ``eth.md``; None writes nothing.
        quick: :data:`QUICK`'s pairs, voxel, keypoints, radii and tutorial pairs, where not given.
        voxel: the registration voxel in metres (default 0.05).
        scenes: scene folder names under ``data/scans`` (default: every one :func:`find_scenes` finds).
        fpfh_radii_voxels: FPFH radii in voxels (default :data:`FPFH_RADII_VOXELS`).
        num_keypoints: random keypoints per scan for feature matching (default 5000).
        max_pairs: at most this many pairs per scene (a seeded subset; None: all).
        plain_pairs: pairs per scene for Open3D's tutorial pipeline (a seeded subset of the scored
            pairs; default :data:`PLAIN_PAIRS`; 0 skips it).
        viewpoint: the sensor position in every scan's frame, or None (not given to either method).
        cache: descriptor cache folder; "default" is ``<out>/cache`` (none without ``out``); None disables it.
        workers: processes for the pairs' matching and registration.
        progress: tqdm bars on stderr; log: where progress lines go.
        seed: ``register``'s seed.
        command: the command line that ran it, for the tables.
        without_cascade: also run each Graphite model with ``register``'s cascade off, beside it.

    Returns:
        dict with ``scenes`` (scene -> method -> figures), ``mean`` (method -> figures averaged over the
        scenes), ``plain`` (the tutorial's subset: scene and mean -> method -> figures on those pairs),
        ``fpfh_best`` (the FPFH label with the highest mean RR, ties to FMR), ``records`` (per pair and
        method), ``settings``, ``machine``, ``seconds`` (stage -> wall time) and ``wall_s``. Figures:
        ``pairs``, ``fmr``, ``fmr_mutual``, ``inlier_ratio``, ``inlier_ratio_mutual``, ``fmr_all_mutual``,
        ``inlier_ratio_all_mutual``, ``ceiling``, ``rr``, ``rr_strict``, ``median_s``, ``mean_s`` (where
        the method has them: the tutorial has no feature-matching figures of its own).

    Raises:
        InvalidArgumentError: unknown scenes, missing data, bad counts or voxel.
    """
    t_start = time.perf_counter()
    pairs_per_scene = QUICK["pairs"] if quick and max_pairs is None else max_pairs
    voxel = check_positive("voxel", voxel if voxel is not None else (QUICK["voxel"] if quick else VOXEL))
    radii = tuple(fpfh_radii_voxels or (QUICK["fpfh_radii_voxels"] if quick else FPFH_RADII_VOXELS))
    num_keypoints = num_keypoints or (QUICK["num_keypoints"] if quick else NUM_KEYPOINTS)
    plain_pairs = plain_pairs if plain_pairs is not None else (QUICK["plain_pairs"] if quick else PLAIN_PAIRS)
    if not all(r > 0 for r in radii) or num_keypoints < 3 or workers < 1 or plain_pairs < 0:
        raise InvalidArgumentError(f"FPFH radii must be > 0, num_keypoints >= 3, workers >= 1 and plain_pairs >= 0, got {radii}, "
                                   f"{num_keypoints}, {workers} and {plain_pairs}")
    if pairs_per_scene is not None and pairs_per_scene < 1:
        raise InvalidArgumentError(f"max_pairs must be >= 1, got {pairs_per_scene}")
    found = find_scenes(data)
    scenes = list(scenes or found)
    missing = [s for s in scenes if s not in found]
    if missing or not scenes:
        raise InvalidArgumentError(f"no ETH scene folder {missing or ''} under {str(Path(data) / SCANS)!r} "
                                   f"(found: {found or 'none'}): pass the shared data folder as data")
    sensor = None if viewpoint is None else tuple(float(v) for v in check_viewpoint(viewpoint))
    th = Thresholds(tau1=TAU1_VOXELS * voxel, tau2=TAU2, ransac_distance=1.5 * voxel)

    pairs, plain = [], set()
    for scene in scenes:
        listed = scene_pairs(Path(data) / SCANS, scene, PAIR_LIST)
        chosen = listed[:pairs_per_scene] if quick else subset(listed, pairs_per_scene, PAIR_SEED)
        pairs += chosen
        plain.update(p.name for p in subset(chosen, plain_pairs, PAIR_SEED + 1) if plain_pairs)
    graphite = graphite_methods(weights, voxel, sensor, without_cascade)
    fpfh = fpfh_methods(radii, voxel, sensor)
    tutorial = tutorial_fpfh(voxel, sensor, TUTORIAL)
    methods = graphite + fpfh
    check_method_labels(methods + [tutorial])
    cache_dir = (None if out is None else Path(out) / "cache") if cache == "default" else cache
    store = DescriptorCache(cache_dir)
    log(f"ETH: {len(scenes)} scenes ({', '.join(scenes)}), {len(pairs)} pairs ({len(plain)} with the tutorial pipeline), "
        f"voxel {voxel:g} m, {num_keypoints} keypoints a scan, FPFH radii {', '.join(f'{r:g}' for r in radii)} voxels; {machine_line()}")

    stage: dict[str, float] = {}
    with limit_threads(1, open3d=True):  # register(num_threads=1)'s describing, timed as such
        context, stage["describe"] = _describe(pairs, plain, Path(data) / SCANS, methods, tutorial, store, num_keypoints, seed, progress)
    context.update(th=th, voxel=voxel, seed=seed, configs={m.name: m.config for m in methods}, fpfh={m.name: m.fpfh for m in methods})
    log(f"described in {stage['describe']:.0f} s (cache: {store.hits} read, {store.misses} computed)")
    t0 = time.perf_counter()
    with _job_runner(context, workers, _eth_pair_job) as run:
        rows = _run_jobs(run, [(p, [m.name for m in methods], p.name in plain) for p in pairs], "ETH: match + register", progress)
    stage["pairs"] = time.perf_counter() - t0
    records = [r for job_rows in rows for r in job_rows]

    result = summaries(records, scenes, th, [m.name for m in methods] + ([TUTORIAL] if plain else []), [m.name for m in fpfh], plain)
    settings = {"data": str(Path(data) / SCANS), "scenes": scenes, "quick": quick, "voxel": voxel, "pairs": len(pairs),
                "max_pairs": pairs_per_scene, "plain_pairs": plain_pairs, "plain_pair_names": sorted(plain),
                "num_keypoints": num_keypoints, "keypoint_seed": KEYPOINT_SEED, "seed": seed, "viewpoint": sensor,
                "weights": [model_label(w) for w in (weights if isinstance(weights, (list, tuple)) else [weights])],
                "patch_radius": {m.name: m.describer.patch_radius for m in graphite},
                "radius_scales": {m.name: list(m.describer.options.radius_scales) for m in graphite},
                "fpfh_radii_voxels": list(radii), "fpfh_max_nn": [fpfh_max_nn(r) for r in radii], "thresholds": th,
                "strict": {"rre_deg": STRICT_RRE_DEG, "rte": STRICT_RTE}, "command": command,
                "graphite_features": graphite_features.__version__}
    stage["total"] = time.perf_counter() - t_start
    result.update(records=records, settings=settings, machine=machine_line(), seconds=stage, wall_s=stage["total"])
    log(f"ETH done in {stage['total']:.0f} s; {machine_line()}")
    if out is not None:
        write_outputs(Path(out), "eth", result, markdown(result), settings, CSV_FIELDS)
    return result


def _describe(pairs: Sequence[Pair], plain: set[str], root: Path, methods: Sequence[StageMethod], tutorial: StageMethod,
              store: DescriptorCache, num_keypoints: int, seed: int, progress: bool) -> tuple[dict, float]:
    """Prepare every scan once, draw its keypoints and seeds, and describe them with every method.

    Returns ``(context, seconds)``: the context the pair jobs read (prepared clouds, keypoint pools,
    seeds, descriptor rows and the seconds ``register`` would spend on each).
    """
    t0 = time.perf_counter()
    roles = {}
    for p in pairs:
        roles.setdefault(p.source, set()).add("source")
        roles.setdefault(p.target, set()).add("target")
    tutorial_clouds = {c for p in pairs if p.name in plain for c in (p.source, p.target)}
    kinds = {m.fpfh: m for m in methods}  # seeds depend only on the describer's kind (FPFH's count or the extractor's)
    ctx = {"prepared": {}, "pool": {}, "seeds": {}, "desc": {}, "first": {}, "seconds": {}, "tutorial": {}}
    bar = tqdm(total=len(roles), desc="ETH: prepare + describe", unit="scan", disable=not progress)
    for cid, used_as in sorted(roles.items()):
        scene, name = cid.split("/", 1)
        raw = np.load(root / scene / f"{name}.npy").astype(np.float64)
        t = time.perf_counter()
        prepared = methods[0].prepare(raw)
        ctx["seconds"]["prepare", cid] = time.perf_counter() - t
        ctx["prepared"][cid] = prepared
        n = len(prepared.points)
        ctx["pool"][cid] = draw_keypoints(n, num_keypoints, KEYPOINT_SEED, _cloud_number(name))
        for fp, kind in kinds.items():
            for role in used_as:
                t = time.perf_counter()
                ctx["seeds"][fp, cid, role] = kind.seeds(prepared, seed if role == "source" else seed + 1)
                ctx["seconds"]["seeds", fp, cid, role] = time.perf_counter() - t
        for m in methods:
            ctx["desc"][m.name, cid, "pool"], _ = m.rows(store, raw, n, ctx["pool"][cid])
            one = m.first_pass()
            for role in used_as:
                picked = None if one is None else one.first_pass_seeds(prepared, ctx["seeds"][m.fpfh, cid, role])
                if picked is not None:
                    rows, seconds = one.rows(store, raw, n, picked)
                    ctx["first"][m.name, cid, role] = (rows, picked)
                    ctx["seconds"]["first", m.name, cid, role] = seconds
            for role in used_as:
                ctx["desc"][m.name, cid, role], ctx["seconds"]["describe", m.name, cid, role] = m.rows(store, raw, n, ctx["seeds"][m.fpfh, cid, role])
        if cid in tutorial_clouds:
            ctx["tutorial"][cid], ctx["seconds"]["describe", TUTORIAL, cid] = tutorial.rows(store, raw, n, np.arange(n))
        bar.update()
    bar.close()
    return ctx, time.perf_counter() - t0


def feature_matching(src_points: np.ndarray, tgt_points: np.ndarray, src_pool: np.ndarray, tgt_pool: np.ndarray,
                     descriptors: dict[str, tuple[np.ndarray, np.ndarray]], T_gt: np.ndarray, tau1: float) -> dict[str, dict]:
    """The feature-matching figures of one pair for each method, on the keypoints in its overlap and on all of them.

    Args:
        src_points, tgt_points: (N, 3) and (M, 3) the prepared scans.
        src_pool, tgt_pool: (K,) and (L,) sorted keypoint indices into them.
        descriptors: method -> ((K, D) source, (L, D) target) descriptors, row-aligned with the pools.
        T_gt: (4, 4) maps the source into the target; tau1: inlier and overlap distance.

    Returns:
        method -> ``inlier_ratio``, ``inlier_ratio_mutual``, ``matches``, ``matches_mutual`` (the overlap's
        keypoints), ``inlier_ratio_all_mutual`` (every keypoint, mutual matches), and the method-free
        ``overlap`` (share of source points in the overlap), ``ceiling`` (:func:`keypoint_ceiling` of the
        overlap's keypoints), ``keypoints_source`` and ``keypoints_target`` (how many are in it).
    """
    s_ov, t_ov = overlap_keypoints(src_points, src_pool, tgt_points, tgt_pool, T_gt, tau1)
    s_rows, t_rows = np.searchsorted(src_pool, s_ov), np.searchsorted(tgt_pool, t_ov)  # rows of the pools (sorted)
    s_kp, t_kp = src_points[s_ov], tgt_points[t_ov]
    base = {"overlap": overlap_share(src_points, tgt_points, T_gt, tau1), "ceiling": keypoint_ceiling(s_kp, t_kp, T_gt, tau1),
            "keypoints_source": len(s_ov), "keypoints_target": len(t_ov)}
    out = {}
    for name, (sd, td) in descriptors.items():
        r = dict(base, inlier_ratio=0.0, inlier_ratio_mutual=0.0, matches=0, matches_mutual=0)
        if len(s_ov) and len(t_ov):
            m = match_pair(s_kp, t_kp, sd[s_rows], td[t_rows], T_gt, tau1)
            r.update({k: m[k] for k in ("inlier_ratio", "inlier_ratio_mutual", "matches", "matches_mutual")})
        r["inlier_ratio_all_mutual"] = match_pair(src_points[src_pool], tgt_points[tgt_pool], sd, td, T_gt, tau1)["inlier_ratio_mutual"]
        out[name] = r
    return out


def _eth_pair_job(job: tuple) -> list[dict]:
    """Feature matching and registration of one pair with the named methods (and the tutorial pipeline)."""
    p, names, with_tutorial = job
    ctx = worker_context()
    th, voxel, seed = ctx["th"], ctx["voxel"], ctx["seed"]
    src, tgt = ctx["prepared"][p.source], ctx["prepared"][p.target]
    matching = feature_matching(src.points, tgt.points, ctx["pool"][p.source], ctx["pool"][p.target],
                                {n: (ctx["desc"][n, p.source, "pool"], ctx["desc"][n, p.target, "pool"]) for n in names}, p.T_gt, th.tau1)
    head = {"benchmark": PAIR_LIST, "group": p.group, "pair": p.name}
    sec = ctx["seconds"]
    rows = []
    for name in names:
        kind = ctx["fpfh"][name]
        first = [ctx["first"].get((name, p.source, "source")), ctx["first"].get((name, p.target, "target"))]
        ran = set()
        t0 = time.perf_counter()
        result = register_described(src, tgt, (ctx["desc"][name, p.source, "source"], ctx["seeds"][kind, p.source, "source"]),
                                    (ctx["desc"][name, p.target, "target"], ctx["seeds"][kind, p.target, "target"]), voxel,
                                    first_pass=None if None in first else tuple(first), config=ctx["configs"][name], seed=seed,
                                    progress=lambda stage, done, total, ran=ran: ran.add(stage))
        stages = time.perf_counter() - t0
        # register describes the first pass, and only when that is turned down the rest, reusing the first pass's
        # descriptors: about the time of describing everything at once, which the full entries record
        if None not in first and "RANSAC" not in ran:
            described = sec["first", name, p.source, "source"] + sec["first", name, p.target, "target"]
        else:
            described = sec["describe", name, p.source, "source"] + sec["describe", name, p.target, "target"]
        seconds = (sec["prepare", p.source] + sec["prepare", p.target] + sec["seeds", kind, p.source, "source"]
                   + sec["seeds", kind, p.target, "target"] + described + stages)
        rows.append({**head, "method": name, **matching[name], **pose_errors(np.asarray(result.transformation), p.T_gt, th),
                     "seconds": seconds})
    if with_tutorial:
        t0 = time.perf_counter()
        result = register_tutorial_described(src, tgt, ctx["tutorial"][p.source], ctx["tutorial"][p.target], voxel, seed=seed)
        stages = time.perf_counter() - t0
        shared = {k: v for k, v in next(iter(matching.values())).items() if k in ("overlap", "ceiling", "keypoints_source", "keypoints_target")}
        rows.append({**head, "method": TUTORIAL, **shared, **pose_errors(np.asarray(result.transformation), p.T_gt, th),
                     "seconds": sec["prepare", p.source] + sec["prepare", p.target] + sec["describe", TUTORIAL, p.source]
                     + sec["describe", TUTORIAL, p.target] + stages})
    return rows


def summarize_rows(rows: Sequence[dict], th: Thresholds) -> dict:
    """One method's figures over some pairs: ``pair_protocol.summarize``'s where the rows have feature
    matching, the SpinNet-style FMR, the keypoint ceiling, RR (the benchmark's and the strict rule's) and
    the median and mean seconds per pair."""
    out = summarize(rows, th) if all("inlier_ratio" in r for r in rows) else {"pairs": len(rows)}
    if "inlier_ratio_all_mutual" in rows[0]:
        irm = np.array([r["inlier_ratio_all_mutual"] for r in rows])
        out.update(fmr_all_mutual=float(np.mean(irm >= th.tau2)), inlier_ratio_all_mutual=float(irm.mean()))
    seconds = [r["seconds"] for r in rows]
    out.update(ceiling=float(np.mean([r["ceiling"] for r in rows])), overlap=float(np.mean([r["overlap"] for r in rows])),
               rr=float(np.mean([r["success"] for r in rows])), rr_pairs=len(rows),
               rr_strict=float(np.mean([r["success"] and r["rre"] < STRICT_RRE_DEG and r["rte"] < STRICT_RTE for r in rows])),
               median_s=float(np.median(seconds)), mean_s=float(np.mean(seconds)))
    return out


def summaries(records: Sequence[dict], scenes: Sequence[str], th: Thresholds, labels: Sequence[str], fpfh_labels: Sequence[str],
              plain: set[str]) -> dict:
    """Per-scene and mean figures of every method, on all pairs and on the tutorial's subset; the best FPFH radius."""

    def table(keep: Callable[[dict], bool], names: Sequence[str]) -> dict:
        per = {sc: {n: summarize_rows(rows, th) for n in names
                    if (rows := [r for r in records if r["group"] == sc and r["method"] == n and keep(r)])} for sc in scenes}
        mean = {}
        for n in names:
            if all(n in per[sc] for sc in scenes):
                pooled = [r["seconds"] for r in records if r["method"] == n and keep(r)]
                mean[n] = {**scene_mean([per[sc][n] for sc in scenes], EXTRA),
                           "median_s": float(np.median(pooled)), "mean_s": float(np.mean(pooled))}
        return {"scenes": per, "mean": mean}

    every = table(lambda r: True, [n for n in labels if n != TUTORIAL])
    on_plain = table(lambda r: r["pair"] in plain, labels) if plain else None
    best = max(fpfh_labels, key=lambda n: (every["mean"][n]["rr"], every["mean"][n]["fmr"])) if fpfh_labels else None
    return {**every, "plain": on_plain, "fpfh_best": best}


# --------------------------------------------------------------------------- tables
COLUMNS = ("method", "pairs", "RR %", "RR strict %", "FMR %", "FMR mutual %", "IR %", "IR mutual %", "FMR all (mutual) %",
           "s / pair median", "s / pair mean")


def _row(label: str, s: dict) -> str:
    cells = [label, str(s["pairs"]), pct(s["rr"]), pct(s["rr_strict"]), pct(s.get("fmr")), pct(s.get("fmr_mutual")),
             pct(s.get("inlier_ratio")), pct(s.get("inlier_ratio_mutual")), pct(s.get("fmr_all_mutual")),
             f"{s['median_s']:.1f}", f"{s['mean_s']:.1f}"]
    return "| " + " | ".join(cells) + " |"


def method_table(figures: dict, best: str | None, columns: Sequence[str] = COLUMNS) -> str:
    """Markdown: one row per method (label -> figures); the best FPFH radius marked."""
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for label, s in figures.items():
        lines.append(_row(label + (" (best FPFH)" if label == best else ""), s))
    return "\n".join(lines)


def markdown(result: dict) -> str:
    """The mean, per-scene and tutorial-subset tables with the protocol, command and machine."""
    s = result["settings"]
    th, v = s["thresholds"], s["voxel"]
    radii = ", ".join(f"{f:g} ({n})" for f, n in zip(s["fpfh_radii_voxels"], s["fpfh_max_nn"]))
    sensor = "not given" if s["viewpoint"] is None else f"at {tuple(s['viewpoint'])} in every scan's frame"
    graphite = "; ".join(f"{k}: {', '.join(s['weights'])} patches of {s['patch_radius'][k]:g} m at radii x {'+'.join(f'{x:g}' for x in r)}"
                         for k, r in s["radius_scales"].items())
    subset_text = f", a seeded subset of at most {s['max_pairs']} per scene" if s["max_pairs"] and not s["quick"] else ""
    text = (f"ETH outdoor scans ({', '.join(s['scenes'])}: {s['pairs']} pairs{subset_text}{', quick' if s['quick'] else ''}), "
            f"voxel {v:g} m, sensor {sensor}. `register(source, target, voxel_size={v:g}, viewpoint=..., seed={s['seed']})` "
            f"with Graphite ({graphite}) and with FPFH through the same stages at radii of {radii} voxels (radius (max_nn)); "
            f"Open3D's tutorial pipeline on {len(s['plain_pair_names'])} of the pairs. RR: RRE < {th.rre_deg:g} deg and "
            f"RTE < {th.rte:g} m; strict: RRE < {STRICT_RRE_DEG:g} deg and RTE < {STRICT_RTE:g} m. FMR / IR: {s['num_keypoints']} "
            f"random keypoints a scan (seed {s['keypoint_seed']}), those in the pair's overlap matched by nearest descriptor, "
            f"inlier within tau1 = {th.tau1:g} m ({TAU1_VOXELS:g} voxels), FMR: IR >= tau2 = {th.tau2:g}; FMR all (mutual): every "
            f"keypoint, mutual matches (the SpinNet / 3DSmoothNet convention). Seconds per pair: one `register` call on one "
            f"thread. Means over the scenes (times: over all pairs).\n\n"
            f"Command: `{s['command'] or 'graphite_bench.eth.evaluate(...)'}`; wall time {result['wall_s']:.0f} s; graphite_features "
            f"{s['graphite_features']}; {result['machine']}.\n")
    best = result["fpfh_best"]
    first = next(iter(result["mean"].values()))
    text += (f"\n#### Mean over {len(s['scenes'])} scenes\n\n" + method_table(result["mean"], best) + "\n\n"
             f"Keypoint ceiling (the IR of a perfect descriptor from these keypoints): {pct(first['ceiling'])} %; "
             f"pairs' mean overlap (source side, within tau1): {pct(first['overlap'])} %.\n")
    for scene, figures in result["scenes"].items():
        shared = next(iter(figures.values()))
        text += (f"\n#### {scene}\n\n" + method_table(figures, best) + f"\n\nKeypoint ceiling {pct(shared['ceiling'])} %, "
                 f"mean overlap {pct(shared['overlap'])} %.\n")
    if result["plain"]:
        text += (f"\n#### Open3D's tutorial pipeline beside the others, on its {len(s['plain_pair_names'])} pairs "
                 f"({', '.join(s['plain_pair_names'])}); mean over the scenes\n\n" + method_table(result["plain"]["mean"], best) + "\n")
        if 5.0 in s["fpfh_radii_voxels"]:
            text += "\nThe tutorial's FPFH is fpfh 5 v's (normals 2 v / 30, FPFH 5 v / 100), so its feature matching is that row's.\n"
    return text
