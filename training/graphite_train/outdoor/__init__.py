"""Synthetic outdoor laser scans: parks, forests and yards scanned by a tilting line scanner or a spinning lidar.

One job a module: ``shapes`` (mesh building blocks), ``terrain`` (the ground's height field),
``props`` (trees, bushes, buildings, street furniture, vehicles, a pavilion, rocks), ``layout``
(scenes of a kind, a reflectivity per triangle), ``scanner`` (the laser patterns), ``returns``
(detection and range noise), ``cast`` (RaycastingScene), ``path`` (scan positions along a walk),
``scans`` (a scan in its sensor's frame, voxelised), ``dataset`` (pairs by overlap, matched
patches in the indoor set's layout, cached), ``compare`` (statistics next to the real ETH scans).
The indoor generator's pair, patch and cache code (``graphite_train.scenes``) is reused as it is.
"""

from .dataset import OutdoorDataConfig, build_outdoor_set, load_or_build_outdoor_set

__all__ = ["OutdoorDataConfig", "build_outdoor_set", "load_or_build_outdoor_set"]
