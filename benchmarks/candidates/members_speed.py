"""``register`` on the 3DMatch pair with two networks, alternating rounds, best of each, one process.

    python benchmarks/candidates/members_speed.py REFERENCE CANDIDATE    # bundled names or weights files
"""
import os
import sys
from pathlib import Path

import graphite_features as gf
from graphite_bench.speed import SENSOR, VOXEL, _best, _pair

reference, candidate = sys.argv[1:3]
src, ref = _pair(Path("../shared/data"))
models = {"reference": gf.default_extractor(VOXEL, reference), "candidate": gf.default_extractor(VOXEL, candidate)}
best = {k: float("inf") for k in models}
print("load", os.getloadavg())
for ext in models.values():
    gf.register(src, ref, VOXEL, features=ext, viewpoint=SENSOR)  # warm-up
for _round in range(3):
    for name, ext in models.items():
        seconds, _ = _best(lambda ext=ext: gf.register(src, ref, VOXEL, features=ext, viewpoint=SENSOR), 2, warm_up=False)
        best[name] = min(best[name], seconds)
print({k: round(v, 3) for k, v in best.items()}, "candidate / reference", round(best["candidate"] / best["reference"], 3))
print("load", os.getloadavg())
