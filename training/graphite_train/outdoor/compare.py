"""Realism check: simple statistics of synthetic outdoor scans next to the real ETH scans (validation only).

    python -m graphite_train.outdoor.compare --data ../shared/data [--scenes 2] [--scans 8] [--json out.json]

Per scan: points, range quantiles and histogram, elevation quantiles (degrees above the sensor's
horizon: the scan pattern and the mount's height), point spacing, the share of near-planar
neighbourhoods (smallest covariance eigenvalue over their sum, at 0.8 m), the nearest-neighbour
distance; per scene: the overlap of its pairs (ETH: the benchmark's ``gt.log`` pairs; synthetic:
every pair of scans within the benchmark's pose distances), at 1.5 voxels as the 3DMatch lists,
also apart for the pairs nearer and farther than 1.5 m.
The real scans are only read, never trained on.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from graphite_features.patches import point_spacing

from ..scenes.fragments import Fragment, relative_pose
from ..scenes.pairs import overlap_ratio
from .dataset import OVERLAP_VOXELS, OutdoorDataConfig, scene_scans
from .scanner import SCANNER_KINDS

#: Range histogram bins (m).
RANGE_BINS = (0.0, 1.0, 2.0, 4.0, 6.0, 8.0, 10.0, 12.0, 15.0, 20.0, np.inf)
#: The ETH scenes of the shared data (validation), and the synthetic kind each resembles.
ETH_SCENES = {"eth_gazebo_summer": "park", "eth_wood_autumn": "forest"}
#: Synthetic pairs farther apart than this are not compared (the ETH lists' farthest pairs are 3.4-3.9 m apart).
PAIR_DISTANCE = 4.0


def planarity(points: np.ndarray, tree: cKDTree, seeds: np.ndarray, radius: float, min_points: int = 10) -> np.ndarray:
    """(S,) smallest covariance eigenvalue over the sum of the three, of the neighbours within ``radius`` of each seed
    (0 on a plane, 1/3 for an isotropic blob; NaN where fewer than ``min_points`` neighbours)."""
    out = np.full(len(seeds), np.nan)
    for k, members in enumerate(tree.query_ball_point(points[seeds], radius)):
        if len(members) >= min_points:
            lam = np.linalg.eigvalsh(np.cov(points[members].T))
            out[k] = lam[0] / max(lam.sum(), 1e-12)
    return out


def scan_statistics(points: np.ndarray, *, radius: float = 0.8, seeds: int = 300, planar_below: float = 0.01) -> dict[str, float]:
    """Statistics of one scan (N, 3) in its sensor's frame (metres): see the module docstring."""
    tree = cKDTree(points)
    r = np.linalg.norm(points, axis=1)
    sample = np.random.default_rng(0).choice(len(points), min(seeds, len(points)), replace=False)
    flat = planarity(points, tree, sample, radius)
    flat = flat[np.isfinite(flat)]
    nn, _ = tree.query(points[sample], k=2)
    hist = np.histogram(r, bins=RANGE_BINS)[0] / len(r)
    elevation = np.degrees(np.arcsin(np.clip(points[:, 2] / np.maximum(r, 1e-12), -1, 1)))
    stats = {"points": float(len(points)), "range_median": float(np.median(r)), "range_p90": float(np.quantile(r, 0.9)),
             "range_max": float(r.max()), "elevation_p10": float(np.quantile(elevation, 0.1)), "elevation_p50": float(np.median(elevation)),
             "elevation_p90": float(np.quantile(elevation, 0.9)), "spacing": point_spacing(points), "nn_distance": float(np.median(nn[:, 1])),
             "planar_share": float((flat < planar_below).mean()), "planarity_median": float(np.median(flat))}
    stats.update({f"range_{lo:g}_{hi:g}": float(h) for lo, hi, h in zip(RANGE_BINS[:-1], RANGE_BINS[1:], hist)})
    return stats


def _fragment(points: np.ndarray, pose: np.ndarray | None = None) -> Fragment:
    return Fragment(points=points, normals=np.zeros_like(points), pose=np.eye(4) if pose is None else pose)


def read_pairs(path: Path) -> list[tuple[int, int, np.ndarray]]:
    """The records of a 3DMatch-format ``gt.log``: (i, j, T), T (4, 4) mapping scan j into scan i's frame."""
    rows = [line.split() for line in Path(path).read_text().splitlines() if line.strip()]
    return [(int(rows[k][0]), int(rows[k][1]), np.array(rows[k + 1:k + 5], dtype=np.float64)) for k in range(0, len(rows), 5)]


def eth_scene(folder: Path) -> tuple[list[np.ndarray], list[tuple[int, int, np.ndarray]]]:
    """The scans (float64) of one ETH scene of the shared data and its ``ETH/gt.log`` pairs (T maps j into i)."""
    pairs = read_pairs(folder / "ETH" / "gt.log")
    count = max(max(i, j) for i, j, _ in pairs) + 1
    return [np.load(folder / f"cloud_bin_{k}.npy").astype(np.float64) for k in range(count)], pairs


def synthetic_scene(cfg: OutdoorDataConfig, seed: int, index: int) -> tuple[list[np.ndarray], list[tuple[int, int, np.ndarray]]]:
    """The scans of synthetic scene ``index`` of ``cfg`` (as the set draws it) and its pairs within :data:`PAIR_DISTANCE`."""
    scans = scene_scans(cfg, np.random.default_rng([seed, index]), index).scans
    pairs = [(i, j, relative_pose(scans[i], scans[j])) for i in range(len(scans)) for j in range(i + 1, len(scans))]
    return [s.points for s in scans], [(i, j, T) for i, j, T in pairs if np.linalg.norm(T[:3, 3]) <= PAIR_DISTANCE]


def summarise(scans: list[np.ndarray], pairs: list[tuple[int, int, np.ndarray]], voxel: float) -> dict[str, float]:
    """Median over the scans of each :func:`scan_statistics`, and the quartiles of the pairs' overlaps."""
    per_scan = [scan_statistics(p) for p in scans]
    out = {k: float(np.median([s[k] for s in per_scan])) for k in per_scan[0]}
    out["points_min"], out["points_max"] = (float(f([s["points"] for s in per_scan])) for f in (np.min, np.max))
    frags = [_fragment(p) for p in scans]
    overlaps = np.array([overlap_ratio(frags[i], frags[j], T, OVERLAP_VOXELS * voxel) for i, j, T in pairs])
    apart = np.array([np.linalg.norm(T[:3, 3]) for _, _, T in pairs])
    if len(overlaps):
        out.update({f"overlap_q{q}": float(np.quantile(overlaps, q / 100)) for q in (10, 25, 50, 75, 90)})
        out["pairs"] = float(len(overlaps))
        for name, near in (("within_1.5m", apart < 1.5), ("beyond_1.5m", apart >= 1.5)):
            if near.any():
                out[f"overlap_q50_{name}"] = float(np.median(overlaps[near]))
    return out


def compare(data: Path, cfg: OutdoorDataConfig, *, seed: int = 0, scenes: int = 2) -> dict[str, dict[str, float]]:
    """Summaries of the ETH validation scenes and of ``scenes`` synthetic scenes of each kind of ``cfg.scene_kinds``."""
    out = {name: summarise(*eth_scene(Path(data) / "scans" / name), 0.05) for name in ETH_SCENES}
    for kind in cfg.scene_kinds:
        one = dataclasses.replace(cfg, scene_kinds=(kind,))
        scans, pairs = [], []
        for s in range(scenes):
            sc, pr = synthetic_scene(one, seed, s)
            pairs += [(i + len(scans), j + len(scans), T) for i, j, T in pr]
            scans += sc
        out[f"synthetic_{kind}"] = summarise(scans, pairs, cfg.voxel)
    return out


def format_table(summaries: dict[str, dict[str, float]]) -> str:
    """A plain-text table: one row per statistic, one column per summary."""
    names = list(summaries)
    keys = [k for k in summaries[names[0]] if all(k in s for s in summaries.values())]
    rows = [["statistic", *names]] + [[k, *(f"{summaries[n][k]:.3g}" for n in names)] for k in keys]
    widths = [max(len(r[c]) for r in rows) for c in range(len(rows[0]))]
    return "\n".join("  ".join(cell.ljust(w) for cell, w in zip(r, widths)) for r in rows)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m graphite_train.outdoor.compare", description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True, help="the shared data folder (../shared/data)")
    p.add_argument("--scenes", type=int, default=2, help="synthetic scenes of each kind (default 2)")
    p.add_argument("--scans", type=int, default=8, help="scans per synthetic scene (default 8)")
    p.add_argument("--kinds", nargs="+", default=["park", "forest"], help="synthetic scene kinds (default park forest)")
    p.add_argument("--scanner", default="tilting", choices=SCANNER_KINDS, help="scanner kind of the synthetic scans (default tilting, as ETH's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None, help="also write the summaries to this file")
    args = p.parse_args(argv)
    cfg = OutdoorDataConfig(scans_per_scene=args.scans, scene_kinds=tuple(args.kinds)).scanned_by(args.scanner)
    summaries = compare(Path(args.data), cfg, seed=args.seed, scenes=args.scenes)
    print(format_table(summaries))
    if args.json:
        Path(args.json).write_text(json.dumps(summaries, indent=1))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
