"""graphite_bench: the benchmark harness that compares graphite_features with Open3D FPFH.

Depends on the SDK (``graphite_features``) only; the SDK never imports it. Install from a
checkout: ``pip install -e ./benchmarks``; ``graphite bench`` runs it.
"""
