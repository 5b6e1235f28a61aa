"""Adaptation: learn from the user's own unlabelled scans, so the descriptors fit their sensor and their places.

::

    from graphite_features.adapt import adapt
    result = adapt(["scan_000.ply", "scan_001.ply", ...], "adapted.pt", viewpoint=(0, 0, 0))
    extractor = GraphiteExtractor(weights="adapted.pt")      # or register(..., features="adapted.pt")

The same from the command line: ``graphite adapt SCAN... -o adapted.pt``. One job a module:
:mod:`~.scans` (reading and preparing the scans), :mod:`~.views` (self-augmented views of one scan),
:mod:`~.pseudo` (pseudo-poses: registering the scans and confirming registrations by triangles),
:mod:`~.pairs` (matched patch pairs as arrays), :mod:`~.losses`, :mod:`~.loop` (the training loop and
its checkpoints), :mod:`~.check` (the label-free before/after check on held-out scans),
:mod:`~.card` (the output's model card) and :mod:`~.run` (the entry point).
"""

from .run import DEFAULT_SIGNALS, SIGNALS, AdaptConfig, AdaptResult, adapt, checkpoint_path

__all__ = ["DEFAULT_SIGNALS", "SIGNALS", "AdaptConfig", "AdaptResult", "adapt", "checkpoint_path"]
