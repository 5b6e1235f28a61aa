"""Scan-like synthetic training data: procedural rooms, depth cameras, sensor noise, TSDF fragments.

One job a module: ``layout`` (rooms), ``camera`` (intrinsics, trajectories), ``render``
(RaycastingScene depth), ``noise`` (sensor model), ``fusion`` (TSDF, 2.5 cm voxels),
``fragments`` (trajectory stretches with exact poses), ``pairs`` (overlap, matched patches),
``dataset`` (the cached set), ``stage`` (the training stage), ``score_stage`` (the detector
alone, descriptors frozen).
"""

from .dataset import ScanDataConfig, ScanPatchSet, build_scan_set, load_or_build_scan_set
from .stage import ScanStage

__all__ = ["ScanDataConfig", "ScanPatchSet", "ScanStage", "build_scan_set", "load_or_build_scan_set"]
