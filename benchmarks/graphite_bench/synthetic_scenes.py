"""Synthetic scan collections with exact poses, for choosing the reconstruction's thresholds off the validation data.

Indoor: a procedural room of the trainer's generator (``graphite_train.scenes``) scanned along one
loop of a hand-held trajectory, ``fragments`` fragments fused from noisy depth frames (with a
drifting tracker, as real fragments are fused), each in its first camera's frame, in capture order
(as the 3DMatch fragments are). Outdoor: a park, forest or yard of the outdoor generator
(``graphite_train.outdoor``) scanned from stations along a walk, each scan in its sensor's frame.

The seeds are far from the trainer's (which draws rooms from small seeds), so the rooms are new to
the bundled models. Every pair whose overlap (share of one scan's points within 1.5 voxels of the
other's under the true pose) is at least 10 % is listed, as 3DMatch's lists are.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from graphite_train.scenes.camera import Intrinsics
from graphite_train.scenes.fragments import Fragment, room_fragments
from graphite_train.scenes.layout import make_room
from graphite_train.scenes.noise import DepthNoise
from graphite_train.scenes.pairs import overlap_ratio

#: Seeds of the synthetic collections (the trainer's rooms come from seeds below 100).
INDOOR_SEED, OUTDOOR_SEED = 7_000_001, 7_000_002
INDOOR_VOXEL, OUTDOOR_VOXEL = 0.025, 0.05
MIN_OVERLAP = 0.1


@dataclass
class Collection:
    """Scans (each (N, 3) in its own frame), their true poses (N, 4, 4) into one frame, and the listed pairs
    ``(i, j, T)`` with T mapping scan j into scan i (gt.log's convention) and overlap >= 10 %."""

    name: str
    scans: list[np.ndarray]
    poses: np.ndarray
    pairs: list[tuple[int, int, np.ndarray, float]]
    voxel: float


def _pairs(frags: list[Fragment], voxel: float) -> list[tuple[int, int, np.ndarray, float]]:
    out = []
    for i in range(len(frags)):
        for j in range(i + 1, len(frags)):
            T = np.linalg.inv(frags[i].pose) @ frags[j].pose  # j into i
            ov = max(overlap_ratio(frags[i], frags[j], T, 1.5 * voxel), overlap_ratio(frags[j], frags[i], np.linalg.inv(T), 1.5 * voxel))
            if ov >= MIN_OVERLAP:
                out.append((i, j, T, float(ov)))
    return out


def indoor_collection(index: int, fragments: int = 24, frames: int = 8) -> Collection:
    """Room ``index``: ``fragments`` fragments along one loop, in capture order, 2.5 cm."""
    rng = np.random.default_rng([INDOOR_SEED, index])
    room = make_room(rng)
    k = rng.uniform(0.7, 1.5)
    noise = DepthNoise(sigma_a=DepthNoise.sigma_a * k, sigma_b=DepthNoise.sigma_b * k)
    frags = room_fragments(room, rng, num_fragments=fragments, frames=frames, span=(0.4, 0.8), intrinsics=Intrinsics(),
                           noise=noise, drift=(0.002, 0.1))
    return Collection(f"room{index}", [f.points for f in frags], np.stack([f.pose for f in frags]), _pairs(frags, INDOOR_VOXEL), INDOOR_VOXEL)


def outdoor_collection(index: int, scans: int = 20) -> Collection:
    """Outdoor scene ``index`` (park, forest, yard in turn): ``scans`` stations along a walk, 5 cm."""
    from graphite_train.outdoor import OutdoorDataConfig
    from graphite_train.outdoor.dataset import scene_scans

    cfg = OutdoorDataConfig(scans_per_scene=scans)
    got = scene_scans(cfg, np.random.default_rng([OUTDOOR_SEED, index]), index).scans
    return Collection(f"outdoor{index}", [f.points for f in got], np.stack([f.pose for f in got]), _pairs(got, OUTDOOR_VOXEL), OUTDOOR_VOXEL)


def write_collection(c: Collection, folder: Path) -> list[Path]:
    """``folder/cloud_bin_k.npy`` per scan, ``poses.npy`` and ``gt.log`` (``i j n`` and the 4x4 mapping j into i); the scan files."""
    folder.mkdir(parents=True, exist_ok=True)
    files = []
    for k, pts in enumerate(c.scans):
        files.append(folder / f"cloud_bin_{k}.npy")
        np.save(files[-1], pts.astype(np.float32))
    np.save(folder / "poses.npy", c.poses)
    lines = []
    for i, j, T, _ in c.pairs:
        lines.append(f"{i}\t{j}\t{len(c.scans)}")
        lines += ["\t".join(f"{v:.10e}" for v in row) for row in T]
    (folder / "gt.log").write_text("\n".join(lines) + "\n")
    return files
