"""graphite_train: the training code behind graphite_features' bundled weights.

Depends on the SDK (``graphite_features``) and on the benchmark harness (``graphite_bench``, for
the held-out mesh split); the SDK never imports it. Install from a checkout: ``pip install -e ./training``.
"""
