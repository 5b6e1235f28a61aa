"""How many patches are flat: the scan-like training set against real redkitchen fragments.

Flat means thinner than T patch radii (:func:`graphite_train.flatness.patch_thickness`, the rule
of ``train_scan.py --flat-thickness``). Real patches are cut as the network cuts them (spread
members, 225 points, ``--radius`` m) around ``--seeds`` random points per fragment (seed 0);
thickness does not depend on the frame, so none is computed. The generator options are
``train_scan.py``'s: the set of a training run is read from its cache. Example (from the repository root)::

    python training/scripts/flat_share.py --scenes 96 --radius-range 0.3 0.5 --radius 0.4
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from graphite_features.patches import gather_patches
from graphite_train.flatness import patch_thickness
from graphite_train.scenes import load_or_build_scan_set
from graphite_train.scenes.options import add_generator_options, generator_config


def real_thickness(fragments: list[Path], radius: float, seeds: int, patch_size: int) -> np.ndarray:
    """(F * seeds,) thickness of spread patches around random points of each (N, 3) fragment."""
    out = []
    for path in fragments:
        points = np.load(path).astype(np.float64)
        picks = np.random.default_rng(0).choice(len(points), min(seeds, len(points)), replace=False)
        patches = gather_patches(cKDTree(points), points, picks, radius, patch_size, sampling="spread")
        rel = (points[patches.index] - points[patches.seeds][:, None]) / radius
        out.append(patch_thickness(rel, patches.mask))
    return np.concatenate(out)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default="../shared/data")
    p.add_argument("--mesh-dir", default="../shared/data/meshes")
    p.add_argument("--cache-dir", default="runs/cache")
    p.add_argument("--radius-range", type=float, nargs=2, default=(0.3, 0.5), metavar=("MIN", "MAX"), help="training patch radii (m)")
    p.add_argument("--radius", type=float, default=0.4, help="patch radius of the real patches (m)")
    p.add_argument("--seeds", type=int, default=1000, help="random patches per real fragment")
    p.add_argument("--thickness", type=float, default=0.03, help="flat below this many patch radii")
    add_generator_options(p, scenes=96)
    args = p.parse_args()
    cfg = generator_config(p, args, frame="toldi", sampling="spread", radius=tuple(args.radius_range))
    train = load_or_build_scan_set(cfg, 0, Path(args.cache_dir), Path(args.mesh_dir), progress=True)
    synthetic = np.concatenate([patch_thickness(train.anchor_feats, train.anchor_mask),
                                patch_thickness(train.pos_feats, train.pos_mask)])
    fragments = sorted((Path(args.data) / "scans" / "3dmatch_redkitchen").glob("cloud_bin_*.npy"))
    real = real_thickness(fragments, args.radius, args.seeds, cfg.patch_size)
    quantiles = [10, 25, 50]
    print(json.dumps({
        "thickness": args.thickness,
        "synthetic": {"patches": len(synthetic), "flat_share": float((synthetic < args.thickness).mean()),
                      "quantiles": dict(zip(map(str, quantiles), np.percentile(synthetic, quantiles).round(4).tolist()))},
        "redkitchen": {"patches": len(real), "fragments": len(fragments), "radius_m": args.radius,
                       "flat_share": float((real < args.thickness).mean()),
                       "quantiles": dict(zip(map(str, quantiles), np.percentile(real, quantiles).round(4).tolist()))},
    }, indent=2))


if __name__ == "__main__":
    main()
