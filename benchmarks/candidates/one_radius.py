"""Decision (b): both networks at one radius (16 voxels), sensor given, feature matching only, every pair of both lists.
FPFH is left out: its descriptors and pairs are those of the three-radius run, which reports its sweep."""
import json

from graphite_bench import threedmatch

r = threedmatch.evaluate(weights=["graphite-scans", "benchmarks/candidates/graphite-scans-kinds128.pt"], methods=("graphite",),
                         viewpoint=True, register=False, cache="runs/bench/cache", workers=1, progress=False, log=print,
                         out="runs/one_radius")
print(json.dumps(r["summary"], indent=1, default=str))
