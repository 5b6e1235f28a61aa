"""The files a reconstruction writes: ``poses.json``, and with ``--map`` the fused cloud and its top view."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import open3d as o3d

from ..io.conversion import to_legacy_point_cloud
from ..viz import _matplotlib, auto_view
from .tasks import load_described

#: Points drawn in ``map.png`` at most (a seeded sample of each scan's share).
MAP_PICTURE_POINTS = 150_000
#: The fused cloud is voxel-downsampled again after this many scans (bounds its memory).
FUSE_EVERY = 8


def poses_document(paths: Sequence[str | None], poses: Sequence[np.ndarray | None], components: Sequence[int | None]) -> dict:
    """``{"scans": [{"path", "pose", "component"}, ...]}`` in input order (poses as 4x4 lists or null)."""
    return {"scans": [{"path": p, "pose": None if T is None else np.asarray(T).tolist(), "component": c}
                      for p, T, c in zip(paths, poses, components)]}


def scan_colours(count: int) -> np.ndarray:
    """(count, 3) RGB in [0, 1], one per scan in input order, spread along a perceptual colour map."""
    from matplotlib import colormaps

    return np.asarray(colormaps["turbo"](np.linspace(0.05, 0.95, max(count, 1))))[:count, :3]


def fuse(files: Sequence[str | os.PathLike], poses: Sequence[np.ndarray], colours: np.ndarray, voxel: float) -> o3d.geometry.PointCloud:
    """The scans' prepared points moved by their poses (N, 4, 4), coloured per scan, voxel-downsampled.

    Only one scan and the fused cloud so far are held; the union is downsampled every few scans.
    """
    fused = o3d.geometry.PointCloud()
    for k, (f, T) in enumerate(zip(files, poses)):
        pts = load_described(f).cloud.points
        pcd = to_legacy_point_cloud(pts @ T[:3, :3].T + T[:3, 3])
        pcd.colors = o3d.utility.Vector3dVector(np.tile(colours[k], (len(pts), 1)))
        fused += pcd
        if (k + 1) % FUSE_EVERY == 0:
            fused = fused.voxel_down_sample(voxel)
    return fused.voxel_down_sample(voxel)


def map_picture(files: Sequence[str | os.PathLike], poses: Sequence[np.ndarray], colours: np.ndarray, path: str | os.PathLike,
                title: str, seed: int = 0) -> Path:
    """A top view of the scans in their component's frame, each scan in its colour (``path``: a picture file).

    "Top" is along the axis the union spreads least (:func:`~graphite_features.viz.auto_view`): the
    vertical for a room or a site.
    """
    Figure, FigureCanvasAgg = _matplotlib()
    rng = np.random.default_rng(seed)
    share = max(1, MAP_PICTURE_POINTS // max(len(files), 1))
    clouds = []
    for f, T in zip(files, poses):
        pts = load_described(f).cloud.points
        if len(pts) > share:
            pts = pts[np.sort(rng.choice(len(pts), share, replace=False))]
        clouds.append(pts @ T[:3, :3].T + T[:3, 3])
    allp = np.concatenate(clouds)
    view = auto_view(allp)
    i, j = ("xyz".index(view[0]), "xyz".index(view[1]))
    fig = Figure(figsize=(8, 8))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(111)
    size = float(np.clip(20000.0 / len(allp), 0.05, 4.0))
    for pts, c in zip(clouds, colours):
        ax.scatter(pts[:, i], pts[:, j], s=size, color=c, linewidths=0, alpha=0.6, rasterized=True)
    ax.set_aspect("equal")
    ax.set_xlabel(view[0])
    ax.set_ylabel(view[1])
    ax.set_title(title, fontsize=10)
    ax.grid(True, linewidth=0.3, alpha=0.5)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    return path
