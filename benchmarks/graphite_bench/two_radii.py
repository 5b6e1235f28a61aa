"""Patch radii matched together: feature matching on the three validation scenes (issue 22, item 3).

Every fragment's 5000 harness keypoints (``draw_keypoints``, as ``graphite bench --parts 3dmatch``)
are described with the sensor given at two or more patch radii (the harness's descriptor cache),
and each pair of both official lists is matched with each radius alone and with the k descriptors
of a patch side by side, (d_R1, ..., d_Rk) / sqrt(k) (32 k numbers, unit length). The
figures are the harness's feature-match recall and inlier ratio (plain nearest neighbours, 0.1 m,
5 %) as means over the scenes. No RANSAC: this screens whether the pairing raises low-overlap
matching before any registration option is built on it. Validation data only.

    python -m graphite_bench.two_radii [--weights NAME_OR_FILE] [--radii-voxels 16 12 [R3 ...]] [--cache runs/bench/cache] [--json F]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def side_by_side(*descriptors: np.ndarray) -> np.ndarray:
    """k unit descriptors of each patch, (S, D1) ... (S, Dk), as one unit descriptor (S, D1 + ... + Dk)."""
    return np.concatenate(descriptors, axis=1) / np.sqrt(len(descriptors))


def _ways(count: int) -> dict:
    """``"R1"`` ... ``"Rk"``: one radius alone; ``"both"``: all ``count`` side by side."""
    return {**{f"R{i + 1}": (lambda d, i=i: d[i]) for i in range(count)}, "both": lambda d: side_by_side(*d)}


def run(data: Path, weights, radii_voxels: tuple[float, ...], cache: Path, log=print) -> dict:
    """Per list and way (``"R1"`` ... ``"Rk"``, ``"both"``): mean FMR and inlier ratio over the scenes (and per scene)."""
    from graphite_features import GraphiteExtractor

    from .descriptors import DescriptorCache, GraphiteMethod
    from .pair_protocol import Thresholds, match_pair
    from .realscan import draw_keypoints
    from .threedmatch import KEYPOINT_SEED, NUM_KEYPOINTS, PAIR_LISTS, SCANS, VOXEL, find_scenes, load_pairs

    th = Thresholds()
    store = DescriptorCache(cache)
    methods = [GraphiteMethod(GraphiteExtractor(weights=weights, patch_radius=r * VOXEL, voxel_size=VOXEL,
                                                viewpoint=(0.0, 0.0, 0.0))) for r in radii_voxels]
    ways = _ways(len(radii_voxels))
    per_scene: dict[tuple[str, str], dict[str, dict]] = {}
    for scene in find_scenes(data):
        folder = Path(data) / SCANS / scene
        lists = {name: load_pairs(folder, name) for name in PAIR_LISTS}
        ids = sorted({c for pairs in lists.values() for q in pairs for c in (q.source, q.target)})
        clouds = {c: np.load(folder / f"{c}.npy").astype(np.float64) for c in ids}
        kps = {c: draw_keypoints(len(clouds[c]), NUM_KEYPOINTS, KEYPOINT_SEED, int(c.rsplit("_", 1)[1])) for c in ids}
        desc = {c: [store.get(m, clouds[c], kps[c])[0] for m in methods] for c in ids}
        for name, pairs in lists.items():
            for way, pick in ways.items():
                ratios = np.array([match_pair(clouds[q.source][kps[q.source]], clouds[q.target][kps[q.target]],
                                              pick(desc[q.source]), pick(desc[q.target]), q.T_gt, th.tau1)["inlier_ratio"]
                                   for q in pairs])
                per_scene.setdefault((name, way), {})[scene] = {"fmr": float(np.mean(ratios >= th.tau2)),
                                                                "inlier_ratio": float(ratios.mean()), "pairs": len(pairs)}
        log(f"{scene} done")
    return {f"{name}/{way}": {"list": name, "way": way,
                              **{k: float(np.mean([s[k] for s in scenes.values()])) for k in ("fmr", "inlier_ratio")},
                              "per_scene": scenes}
            for (name, way), scenes in per_scene.items()}


def markdown(result: dict, radii_voxels: tuple[float, ...]) -> str:
    """One row per list: FMR / inlier ratio (%) of each way."""
    names = {**{f"R{i + 1}": f"{r:g} voxels" for i, r in enumerate(radii_voxels)},
             "both": "both, side by side" if len(radii_voxels) == 2 else f"all {len(radii_voxels)}, side by side"}
    lines = ["| list | " + " | ".join(names.values()) + " |", "| --- |" + " --- |" * len(names)]
    for name in sorted({r["list"] for r in result.values()}, key=lambda n: n != "3DMatch"):
        cells = [result[f"{name}/{w}"] for w in names]
        lines.append(f"| {name} | " + " | ".join(f"{100 * c['fmr']:.1f} / {100 * c['inlier_ratio']:.1f}" for c in cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default="../shared/data")
    ap.add_argument("--weights", default=None, help="a bundled model's name or a weights file (default: the default model)")
    ap.add_argument("--radii-voxels", type=float, nargs="+", default=[16.0, 12.0], metavar="R",
                    help="two or more patch radii in voxels (default 16 12)")
    ap.add_argument("--cache", default="runs/bench/cache")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    radii = tuple(args.radii_voxels)
    if len(radii) < 2 or len(set(radii)) != len(radii) or min(radii) <= 0:
        ap.error(f"--radii-voxels needs two or more distinct positive radii, got {args.radii_voxels}")
    result = run(Path(args.data), args.weights, radii, Path(args.cache))
    print("mean over scenes, FMR / inlier ratio (%), sensor given\n" + markdown(result, radii))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
