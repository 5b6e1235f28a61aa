"""How repeatable the patches' local reference frames are on real scan pairs (redkitchen).

For points of a source fragment that have a target point within half a voxel under the ground
truth, the frame of the source patch (rotated by the true pose) is compared with the frame of the
target patch at that point. A frame is repeatable when both its x and its z axis agree within
15 degrees: only then does a descriptor computed in the frame see the same coordinates twice.
The ``"axial"`` rule's networks never read x, so its frame is repeatable when z agrees.
No network is involved, so this isolates the frame rule from the learned part.

Example::

    python -m graphite_bench.frames --data ../shared/data --pairs 40
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from graphite_features.config import FRAMES
from graphite_features.patches import gather_patches, local_reference_frames

from . import threedmatch

#: A frame is repeatable when its x and z axes agree within this angle (degrees).
TOLERANCE_DEG = 15.0


def patch_frames(points: np.ndarray, seeds: np.ndarray, radius: float, num_points: int, frame: str,
                 viewpoint: np.ndarray | None) -> np.ndarray:
    """(S, 3, 3) frames of the patches around ``seeds`` of ``points`` (N, 3), as the extractor cuts them."""
    p = gather_patches(cKDTree(points), points, seeds, radius, num_points)
    rel = points[p.index] - points[p.seeds][:, None, :]
    rel[~p.mask] = 0.0
    towards = None if viewpoint is None else viewpoint[None, :] - points[seeds]
    return local_reference_frames(rel, p.mask, p.radius, frame, towards)


def frame_agreement(src: np.ndarray, tgt: np.ndarray, T: np.ndarray, *, frame: str, viewpoint: bool, radius: float = 0.25,
                    num_points: int = 225, count: int = 300, max_gap: float = 0.0125, seed: int = 0) -> np.ndarray | None:
    """Angles (K, 2) in degrees between the x and z axes of corresponding source and target frames.

    Args:
        src, tgt: (N, 3) float64 fragments; T: (4, 4) maps src into tgt's frame.
        frame: the LRF rule. viewpoint: sign z towards each fragment's origin (its sensor).
        count: correspondences drawn (at most) among source points with a target point within ``max_gap``.

    Returns:
        None when fewer than 20 correspondences exist.
    """
    tree = cKDTree(tgt)
    gap, nearest = tree.query(src @ T[:3, :3].T + T[:3, 3])
    candidates = np.flatnonzero(gap < max_gap)
    if len(candidates) < 20:
        return None
    i = np.sort(np.random.default_rng(seed).choice(candidates, min(count, len(candidates)), replace=False))
    sensor = np.zeros(3) if viewpoint else None  # each fragment's own origin
    fs = np.matmul(T[:3, :3][None], patch_frames(src, i, radius, num_points, frame, sensor))
    ft = patch_frames(tgt, nearest[i], radius, num_points, frame, sensor)
    cos = np.einsum("sik,sik->sk", fs, ft)[:, [0, 2]]
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def evaluate(data: str | Path, *, pairs: int = 40, radius: float = 0.25) -> dict:
    """Repeatability of every frame rule, with and without the viewpoint, on ``pairs`` 3DMatch pairs."""
    scene = Path(data) / threedmatch.SCENE
    chosen = threedmatch.load_pairs(scene, "3DMatch", max_pairs=pairs)
    angles: dict[tuple[str, bool], list[np.ndarray]] = {}
    for q in chosen:
        src = np.load(scene / f"{q.source}.npy").astype(np.float64)
        tgt = np.load(scene / f"{q.target}.npy").astype(np.float64)
        for frame in FRAMES:
            for viewpoint in (False, True):
                a = frame_agreement(src, tgt, q.T_gt, frame=frame, viewpoint=viewpoint, radius=radius)
                if a is not None:
                    angles.setdefault((frame, viewpoint), []).append(a)
    out = {f"{frame}{' + viewpoint' if viewpoint else ''}": summarise(np.concatenate(parts), frame)
           for (frame, viewpoint), parts in angles.items()}
    return {"pairs": len(chosen), "radius": radius, "tolerance_deg": TOLERANCE_DEG, "rules": out}


def summarise(angles: np.ndarray, frame: str) -> dict:
    """Shares of (K, 2) x and z angles (degrees) that are flipped or within the tolerance.

    A frame is repeatable when both axes agree, or z alone for ``"axial"`` (its networks never read x).
    """
    x_ok, z_ok = angles[:, 0] < TOLERANCE_DEG, angles[:, 1] < TOLERANCE_DEG
    frame_ok = z_ok if frame == "axial" else x_ok & z_ok
    return {"patches": len(angles), "z_flipped": float((angles[:, 1] > 90).mean()), "z_ok": float(z_ok.mean()),
            "x_ok": float(x_ok.mean()), "frame_ok": float(frame_ok.mean())}


def markdown(result: dict) -> str:
    rows = [f"| {name} | {r['z_flipped']:.1%} | {r['z_ok']:.1%} | {r['x_ok']:.1%} | **{r['frame_ok']:.1%}** | {r['patches']} |"
            for name, r in result["rules"].items()]
    head = (f"{result['pairs']} redkitchen 3DMatch pairs, patch radius {result['radius']:g} m, axes within "
            f"{result['tolerance_deg']:g} deg:\n\n| frame rule | z flipped | z ok | x ok | frame ok | patches |\n| --- | --- | --- | --- | --- | --- |\n")
    return head + "\n".join(rows) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True, help="the shared data folder")
    p.add_argument("--pairs", type=int, default=40, help="seeded random 3DMatch pairs (default 40)")
    p.add_argument("--radius", type=float, default=0.25, help="patch radius, metres (default 0.25)")
    p.add_argument("--json", default=None, help="also write the figures to this file")
    args = p.parse_args(argv)
    result = evaluate(args.data, pairs=args.pairs, radius=args.radius)
    print(markdown(result))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
