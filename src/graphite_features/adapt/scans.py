"""The user's scans, read, checked and prepared once for every stage of adaptation."""

from __future__ import annotations

import hashlib
import os
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import GraphiteWarning, InvalidArgumentError, check_positive, check_viewpoint
from ..extractor import MIN_CLOUD_POINTS
from ..io.conversion import as_point_set, read_point_cloud
from ..pipeline import prepare_cloud
from ..registration import _check_voxel_units, estimate_voxel_size
from .pairs import Cloud

#: Fewest scans adaptation takes: some are held out, and a registration is confirmed by a triangle of them.
MIN_SCANS = 5


@dataclass(frozen=True)
class ScanSet:
    """The scans, prepared: voxel-downsampled with unit normals, each with its sensor position or None.

    Attributes:
        names: a name per scan (its file path, or ``scan N`` for an in-memory cloud).
        clouds: the prepared scans (:class:`~graphite_features.adapt.pairs.Cloud`), in their own coordinates.
        voxel: the voxel they were prepared with (their units).
        voxel_given: whether the caller gave it (else estimated: the median of the scans' estimates).
    """

    names: list[str]
    clouds: list[Cloud]
    voxel: float
    voxel_given: bool

    def __len__(self) -> int:
        return len(self.clouds)

    def fingerprint(self) -> str:
        """SHA-256 of the prepared points, normals and sensors: what a checkpoint must have been made from."""
        h = hashlib.sha256(repr(self.voxel).encode())
        for c in self.clouds:
            h.update(np.ascontiguousarray(c.points).tobytes())
            h.update(np.ascontiguousarray(c.normals).tobytes())
            h.update(b"-" if c.sensor is None else np.asarray(c.sensor, dtype=np.float64).tobytes())
        return h.hexdigest()


def load_scans(scans: Sequence, *, voxel_size: float | None = None, viewpoint=None, expects_viewpoint: bool = False) -> ScanSet:
    """Read and prepare the scans (the caller's clouds are never modified).

    Args:
        scans: file paths (any format :func:`~graphite_features.io.read_point_cloud` reads) or clouds
            (anything :func:`~graphite_features.io.conversion.as_point_set` takes), at least :data:`MIN_SCANS`.
        voxel_size: the voxel in the scans' units; None: the median of
            :func:`~graphite_features.registration.estimate_voxel_size` over the scans.
        viewpoint: one sensor position (3,) for every scan, in each scan's own coordinates (``(0, 0, 0)``
            for scans in their sensor's frame); None: each scan's own (a PCD file's ``VIEWPOINT``) or none.
        expects_viewpoint: the model expects a sensor position: warn once when a scan has none.

    Raises:
        InvalidArgumentError: fewer than :data:`MIN_SCANS` scans, a scan given twice, a bad voxel
            or one far below a scan's point spacing (a unit mistake).
        InvalidPointCloudError: a missing, unreadable, empty, tiny or non-finite scan (the message names it).
    """
    if isinstance(scans, (str, os.PathLike)) or not isinstance(scans, Sequence):
        raise InvalidArgumentError("scans must be a list of cloud files or clouds")
    if len(scans) < MIN_SCANS:
        raise InvalidArgumentError(f"adaptation needs at least {MIN_SCANS} scans of the same kind, got {len(scans)}")
    paths = [str(Path(s).resolve()) for s in scans if isinstance(s, (str, os.PathLike))]
    if len(set(paths)) != len(paths):
        raise InvalidArgumentError("a scan file is given twice")
    names, sets = [], []
    for k, s in enumerate(scans):
        name = str(s) if isinstance(s, (str, os.PathLike)) else f"scan {k}"
        ps = read_point_cloud(s) if isinstance(s, (str, os.PathLike)) else s
        names.append(name)
        sets.append(as_point_set(ps, name=name, min_points=MIN_CLOUD_POINTS))
    given = voxel_size is not None
    voxel = check_positive("voxel_size", voxel_size) if given else float(np.median([estimate_voxel_size(ps) for ps in sets]))
    _check_voxel_units(voxel, given, {name: ps.points for name, ps in zip(names, sets)})
    shared = None if viewpoint is None else check_viewpoint(viewpoint)
    clouds = []
    for name, ps in zip(names, sets):
        down = prepare_cloud(ps, voxel, name=name)
        sensor = shared if shared is not None else ps.viewpoint
        clouds.append(Cloud(down.points, down.normals, None if sensor is None else np.array(sensor, dtype=np.float64)))
    missing = sum(c.sensor is None for c in clouds)
    if expects_viewpoint and missing:
        warnings.warn(f"{missing} of {len(clouds)} scans carry no sensor position and the model's frames face the sensor: "
                      "give viewpoint=(x, y, z) (--viewpoint X Y Z; 0 0 0 for scans in their sensor's frame)",
                      GraphiteWarning, stacklevel=3)
    return ScanSet(names, clouds, voxel, given)
