"""Does the score head detect? Top-k keypoints by score against k random and k farthest-point ones.

On pairs spread over each validation scene's 3DMatch and 3DLoMatch lists, every fragment's 5000
harness keypoints (``draw_keypoints``, seed 0, as ``graphite bench --parts 3dmatch``) are
described once with the sensor given (descriptors, scores, detected keypoints; cached). Then for
each k, each fragment keeps k of its 5000 patches three ways:

* ``score``: the k highest scores (the detector);
* ``score-nms``: by descending score, skipping any patch within 0.1 m of one already kept
  (non-maximum suppression, as detectors pick keypoints), then, if fewer than k remain, the
  highest-scored of the skipped ones (asked for with ``--selections``);
* ``random``: the first k of a seeded shuffle;
* ``fps``: k farthest-point picks among the 5000 seed positions.

and the pair protocol runs on the kept patches: plain nearest-neighbour matches, the inlier
ratio and feature-match recall (0.1 m, 5 %), and Open3D correspondence RANSAC as in the harness
(registration recall: RRE < 15 deg, RTE < 0.3 m). Repeatability: the share of kept source
patches lying in the overlap (a target point within 3.75 cm under the true pose) that have a
kept target patch within 0.1 m. Figures are means over the scenes. Validation data only.

    python -m graphite_bench.detector [--weights NAME_OR_FILE] [--selections score score-nms random fps] [--pairs 12]
        [--k 250 500 1000 2500] [--cache DIR] [--json F]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

SELECTIONS = ("score", "score-nms", "random", "fps")
#: What a run measures unless told otherwise (``--selections``).
DEFAULT_SELECTIONS = ("score", "random", "fps")
#: score-nms keeps no two patches closer than this (the inlier distance tau1, metres).
NMS_DISTANCE = 0.1
#: A source patch is in the overlap when a target point lies this close under the true pose (1.5 voxels).
OVERLAP_DISTANCE = 0.0375
#: A kept source patch repeats when a kept target patch lies this close (the inlier distance tau1).
REPEAT_DISTANCE = 0.1


def described(ext, points: np.ndarray, seeds: np.ndarray, cache: Path | None, key: str) -> dict[str, np.ndarray]:
    """``ext.compute(points, seeds)`` as arrays (seeds, descriptors, scores, keypoint_indices), cached under ``key``."""
    path = None if cache is None else cache / f"{key}.npz"
    if path is not None and path.is_file():
        with np.load(path) as z:
            return dict(z)
    f = ext.compute(points, seeds)
    arrays = dict(seeds=f.seeds, descriptors=f.descriptors, scores=f.scores, keypoint_indices=f.keypoint_indices)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(path.with_name(path.stem + ".tmp.npz"), **arrays)
        path.with_name(path.stem + ".tmp.npz").replace(path)
    return arrays


def select(kind: str, k: int, positions: np.ndarray, scores: np.ndarray, rng_seed: int) -> np.ndarray:
    """Rows of the k patches a selection keeps, from (S, 3) seed positions and (S,) scores."""
    from graphite_features.patches import select_seeds

    k = min(k, len(scores))
    if kind == "score":
        return np.argsort(-scores, kind="stable")[:k]
    if kind == "score-nms":
        return suppressed_by_score(positions, scores, k, NMS_DISTANCE)
    if kind == "random":
        return np.random.default_rng(rng_seed).permutation(len(scores))[:k]
    return select_seeds(positions, None, default_count=k, method="fps", rng_seed=rng_seed)


def suppressed_by_score(positions: np.ndarray, scores: np.ndarray, k: int, distance: float) -> np.ndarray:
    """Rows of k patches by descending score, none within ``distance`` of a better one already kept;
    when fewer than k survive, the best-scored suppressed rows fill the rest. positions (S, 3), scores (S,)."""
    order = np.argsort(-scores, kind="stable")
    near = cKDTree(positions).query_ball_point(positions, distance)
    blocked = np.zeros(len(scores), dtype=bool)
    kept = []
    for i in order:
        if not blocked[i]:
            kept.append(i)
            if len(kept) == k:
                return np.asarray(kept, dtype=np.int64)
            blocked[near[i]] = True
    taken = np.zeros(len(scores), dtype=bool)
    taken[kept] = True
    rest = order[~taken[order]][: k - len(kept)]
    return np.concatenate([np.asarray(kept, dtype=np.int64), rest])


def repeatability(src_kept: np.ndarray, tgt_kept: np.ndarray, tgt_cloud_tree: cKDTree, T_gt: np.ndarray) -> float:
    """Share of kept source positions (K, 3) in the overlap with a kept target position (L, 3) within 0.1 m."""
    moved = src_kept @ T_gt[:3, :3].T + T_gt[:3, 3]
    inside = tgt_cloud_tree.query(moved, distance_upper_bound=OVERLAP_DISTANCE)[0] < np.inf
    if not inside.any():
        return float("nan")
    d = cKDTree(tgt_kept).query(moved[inside])[0]
    return float(np.mean(d < REPEAT_DISTANCE))


def run(data: Path, scenes: list[str], lists: list[str], pairs_per_list: int, ks: list[int], cache: Path | None,
        log=print, weights=None, selections=DEFAULT_SELECTIONS) -> dict:
    """Per (list, selection, k): ``repeatability``, ``inlier_ratio``, ``fmr``, ``rr`` as means over scenes (and per scene).

    ``weights``: a bundled model's name or a weights file (None: the default model)."""
    from graphite_features.registration import default_extractor
    from graphite_features.weights import state_dict_checksum

    from .pair_protocol import RansacSettings, Thresholds, match_pair, pose_errors, ransac_pose
    from .realscan import draw_keypoints
    from .seed_curve import spread_pairs
    from .threedmatch import KEYPOINT_SEED, NUM_KEYPOINTS, SCANS, VOXEL, read_gt_log

    th, ransac = Thresholds(), RansacSettings()
    ext = default_extractor(VOXEL, weights).replace(viewpoint=(0.0, 0.0, 0.0))
    model_key = state_dict_checksum(ext.model.state_dict())[:16]
    clouds: dict[tuple[str, int], np.ndarray] = {}
    features: dict[tuple[str, int], dict] = {}
    trees: dict[tuple[str, int], cKDTree] = {}

    def fragment(scene: str, n: int):
        if (scene, n) not in features:
            pts = np.load(Path(data) / SCANS / scene / f"cloud_bin_{n}.npy").astype(np.float64)
            seeds = draw_keypoints(len(pts), NUM_KEYPOINTS, KEYPOINT_SEED, n)
            key = hashlib.sha256(f"{model_key}:{scene}:{n}:{len(pts)}:{seeds.sum()}".encode()).hexdigest()[:24]
            clouds[scene, n], features[scene, n] = pts, described(ext, pts, seeds, cache, key)
            trees[scene, n] = cKDTree(pts)
        return clouds[scene, n], features[scene, n], trees[scene, n]

    rows: dict[tuple[str, str, int], dict[str, list]] = {}
    t0 = time.perf_counter()
    for scene in scenes:
        for list_name in lists:
            for i, j, T in spread_pairs(read_gt_log(Path(data) / SCANS / scene / list_name / "gt.log"), pairs_per_list):
                (src, fs, _), (tgt, ft, tgt_tree) = fragment(scene, j), fragment(scene, i)
                ps, pt = src[fs["seeds"]], tgt[ft["seeds"]]
                for kind in selections:
                    for k in ks:
                        a, b = select(kind, k, ps, fs["scores"], j), select(kind, k, pt, ft["scores"], i)
                        m = match_pair(ps[a], pt[b], fs["descriptors"][a], ft["descriptors"][b], T, th.tau1)
                        pose = ransac_pose(ps[a], pt[b], m["corres"], th.ransac_distance, ransac)
                        cell = rows.setdefault((list_name, kind, k), {})
                        cell.setdefault(scene, []).append(
                            {"repeatability": repeatability(ps[a], pt[b], tgt_tree, T), "inlier_ratio": m["inlier_ratio"],
                             "success": pose_errors(pose, T, th)["success"]})
            log(f"{scene} {list_name}: {time.perf_counter() - t0:.0f} s")
    out = {}
    for (list_name, kind, k), per_scene in rows.items():
        scene_figures = {}
        for scene, recs in per_scene.items():
            ir = np.array([r["inlier_ratio"] for r in recs])
            scene_figures[scene] = {"repeatability": float(np.nanmean([r["repeatability"] for r in recs])),
                                    "inlier_ratio": float(ir.mean()), "fmr": float(np.mean(ir >= th.tau2)),
                                    "rr": float(np.mean([r["success"] for r in recs])), "pairs": len(recs)}
        mean = {f: float(np.mean([s[f] for s in scene_figures.values()])) for f in ("repeatability", "inlier_ratio", "fmr", "rr")}
        out[f"{list_name}/{kind}/{k}"] = {"list": list_name, "selection": kind, "k": k, **mean, "per_scene": scene_figures}
    return out


def markdown(result: dict, ks: list[int], lists: list[str], selections=DEFAULT_SELECTIONS) -> str:
    """One table per list: rows k, columns repeatability / FMR / RR for each selection."""
    lines = []
    for list_name in lists:
        lines += [f"**{list_name}** (mean over scenes): repeatability / FMR / RR, %", "",
                  "| k | " + " | ".join(selections) + " |", "| --- |" + " --- |" * len(selections)]
        for k in ks:
            cells = [result[f"{list_name}/{s}/{k}"] for s in selections]
            lines.append(f"| {k} | " + " | ".join(f"{100 * c['repeatability']:.1f} / {100 * c['fmr']:.1f} / {100 * c['rr']:.1f}"
                                                   for c in cells) + " |")
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    from .seed_curve import add_pair_options, scenes_of
    from .threedmatch import PAIR_LISTS

    ap = argparse.ArgumentParser(prog=prog or "python -m graphite_bench.detector", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_pair_options(ap, list(PAIR_LISTS))
    ap.add_argument("--k", type=int, nargs="+", default=[250, 500, 1000, 2500])
    ap.add_argument("--cache", default=None, help="folder for the described fragments (default: none)")
    ap.add_argument("--json", default=None)
    ap.add_argument("--selections", nargs="+", choices=SELECTIONS, default=list(DEFAULT_SELECTIONS))
    ap.add_argument("--weights", default=None, help="a bundled model's name or a weights file (default: the default model)")
    args = ap.parse_args(argv)
    scenes = scenes_of(args)
    print(f"model {args.weights or 'default'}; scenes {', '.join(scenes)}; lists {', '.join(args.lists)}; {args.pairs} pairs each; k {args.k}; "
          f"load {os.getloadavg()[0]:.1f}")
    result = run(Path(args.data), scenes, args.lists, args.pairs, args.k, None if args.cache is None else Path(args.cache),
                 weights=args.weights, selections=tuple(args.selections))
    print(markdown(result, args.k, args.lists, tuple(args.selections)))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
