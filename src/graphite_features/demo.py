"""``graphite demo``: register the bundled real 3DMatch scan pair and report errors against ground truth."""

from __future__ import annotations

import importlib.resources
import time
from pathlib import Path

import numpy as np

from .evaluation.metrics import relative_pose_errors
from .registration import register

#: 3DMatch's registration success rule: rotation < 15 degrees and translation < 0.3 m.
SUCCESS_RRE_DEG, SUCCESS_RTE_M = 15.0, 0.3


def load_sample_pair() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The bundled sample: a real 3DMatch fragment pair at 2.5 cm, (N, 3) and (M, 3) float32 in
    metres, and the (4, 4) ground truth mapping source into target (GeoTransformer demo data, MIT)."""
    path = importlib.resources.files("graphite_features") / "data" / "sample_pair.npz"
    with importlib.resources.as_file(path) as p, np.load(p) as z:
        return z["source"], z["target"], z["T_gt"]


def run_demo(out_dir: str | Path = "graphite_demo", quiet: bool = False, features: str = "both") -> int:
    """Register the sample pair with each feature kind, print errors, return 0 if every run succeeded."""
    src, tgt, gt = load_sample_pair()
    kinds = ("graphite", "fpfh") if features == "both" else (features,)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    ok = True
    if not quiet:
        print(f"sample pair: source {len(src)} points, target {len(tgt)} points (3DMatch, metres)")
    for kind in kinds:
        t0 = time.perf_counter()
        result = register(src, tgt, voxel_size=0.025, features=kind, seed=0)
        seconds = time.perf_counter() - t0
        rre, rte = relative_pose_errors(np.asarray(result.transformation), gt)
        success = rre < SUCCESS_RRE_DEG and rte < SUCCESS_RTE_M
        ok &= success
        np.savetxt(out_dir / f"transformation_{kind}.txt", np.asarray(result.transformation))
        if not quiet:
            print(f"{kind:9s} rotation error {rre:6.2f} deg  translation error {rte:.3f} m  fitness {result.fitness:.3f}  "
                  f"time {seconds:.2f} s  {'success' if success else 'FAILED'}")
    return 0 if ok else 1
