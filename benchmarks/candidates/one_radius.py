"""Two networks at one radius (16 voxels), sensor given, feature matching only, every pair of both lists.

FPFH is left out: a decision that uses this runs the harness with FPFH's sweep beside it.

    python benchmarks/candidates/one_radius.py REFERENCE CANDIDATE    # bundled names or weights files
"""
import json
import sys

from graphite_bench import threedmatch

r = threedmatch.evaluate(weights=sys.argv[1:3], methods=("graphite",), viewpoint=True, register=False,
                         cache="runs/bench/cache", workers=1, progress=False, log=print, out="runs/one_radius")
print(json.dumps(r["summary"], indent=1, default=str))
