"""register on the 3DMatch pair with the shipped network and the candidate, alternating rounds, best of each, one process."""
import os
import time
from pathlib import Path

import graphite_features as gf
from graphite_bench.speed import SENSOR, VOXEL, _pair

src, ref = _pair(Path("../shared/data"))
models = {"graphite-scans": gf.default_extractor(VOXEL),
          "candidate": gf.default_extractor(VOXEL, "benchmarks/candidates/graphite-scans-kinds128.pt")}
best = {k: float("inf") for k in models}
print("load", os.getloadavg())
for ext in models.values():
    gf.register(src, ref, VOXEL, features=ext, viewpoint=SENSOR)  # warm-up
for _round in range(3):
    for name, ext in models.items():
        for _ in range(2):
            t0 = time.perf_counter()
            gf.register(src, ref, VOXEL, features=ext, viewpoint=SENSOR)
            best[name] = min(best[name], time.perf_counter() - t0)
print({k: round(v, 3) for k, v in best.items()}, "candidate / shipped", round(best["candidate"] / best["graphite-scans"], 3))
print("load", os.getloadavg())
