"""Redkitchen FMR and inlier ratios from cached descriptors only (no RANSAC, so no registration recall).

The same pairs, keypoints, descriptors (the harness's cache), matching and summaries as
:func:`graphite_bench.threedmatch.evaluate`; for when the machine is too loaded for the RANSAC part.
A method whose descriptors are not all cached is skipped. Run from the repository root (the
defaults of ``--data`` and ``--cache`` are relative to it)::

    python -m graphite_bench.match_only runs/mixed.pt bundled --cache runs/bench/cache
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from graphite_features import GraphiteExtractor

from . import threedmatch
from .descriptors import DescriptorCache, FpfhMethod, GraphiteMethod
from .pair_protocol import Thresholds, match_pair, summarize
from .realscan import draw_keypoints

KEYS = ("fmr", "fmr_mutual", "inlier_ratio", "inlier_ratio_mutual", "pairs")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m graphite_bench.match_only", description=__doc__.splitlines()[0])
    p.add_argument("weights", nargs="*", help="weights files, or 'bundled'")
    p.add_argument("--fpfh-radii", type=float, nargs="*", default=list(threedmatch.FPFH_RADII),
                   help="FPFH radii (m) to score, among the harness's sweep")
    p.add_argument("--data", default="../shared/data")
    p.add_argument("--cache", default="runs/bench/cache")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    scene = Path(args.data) / threedmatch.SCENE
    lists = {name: threedmatch.load_pairs(scene, name) for name in threedmatch.PAIR_LISTS}
    ids = sorted({c for pairs in lists.values() for q in pairs for c in (q.source, q.target)})
    clouds = {c: np.load(scene / f"{c}.npy").astype(np.float64) for c in ids}
    kps = {c: draw_keypoints(len(clouds[c]), threedmatch.NUM_KEYPOINTS, threedmatch.KEYPOINT_SEED, int(c.rsplit("_", 1)[1]))
           for c in ids}
    methods = {w: GraphiteMethod(GraphiteExtractor(weights=None if w == "bundled" else w)) for w in args.weights}
    methods.update({f"fpfh {r:.2f} m": FpfhMethod(radius=float(r), normal_radius=2 * threedmatch.VOXEL,
                                                   max_nn=threedmatch.FPFH_MAX_NN) for r in args.fpfh_radii})
    cache, th, out = DescriptorCache(args.cache), Thresholds(), {}
    for label, m in methods.items():
        folder = Path(args.cache) / m.key()["method"]
        paths = [folder / f"{cache.cache_key(m, clouds[c], kps[c])[:32]}.npz" for c in ids]
        if not all(q.is_file() for q in paths):
            print(f"{label}: {sum(q.is_file() for q in paths)}/{len(ids)} fragments cached, skipped")
            continue
        desc = {c: cache.get(m, clouds[c], kps[c])[0] for c in ids}
        out[label] = {}
        for name, pairs in lists.items():
            rows = []
            for q in pairs:
                r = match_pair(clouds[q.source][kps[q.source]], clouds[q.target][kps[q.target]], desc[q.source],
                               desc[q.target], q.T_gt, th.tau1)
                del r["corres"], r["corres_mutual"]
                rows.append(r)
            s = summarize(rows, th)
            out[label][name] = {k: s[k] for k in KEYS}
        print(label, json.dumps(out[label]))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
