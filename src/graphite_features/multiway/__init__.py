"""Many scans, one map: :func:`reconstruct` puts a collection of scans in one frame.

One module a job: :mod:`.tasks` (what the workers do: read, describe, register), :mod:`.store`
(the output folder and its cache), :mod:`.signatures` (global signatures, candidate pairs),
:mod:`.verify` (each edge's checks, cycle consistency), :mod:`.graph` (components, Open3D's pose
graph), :mod:`.output` (poses.json, the map), :mod:`.run` (the call that composes them).
"""

from .config import ReconstructionConfig
from .run import PairResult, Reconstruction, reconstruct

__all__ = ["PairResult", "Reconstruction", "ReconstructionConfig", "reconstruct"]
