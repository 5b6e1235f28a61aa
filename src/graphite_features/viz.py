"""Off-screen pictures of registrations, keypoints and descriptors (matplotlib, written to files).

Every ``plot_*`` function draws on a fresh matplotlib ``Figure`` with the Agg canvas and saves it
to ``path``: no window is ever opened and pyplot's global state is left alone, so the functions
are safe on headless servers, in CI and inside notebooks. The format follows the file suffix
(``.png``, ``.pdf``, ``.svg``, ...). matplotlib is an optional dependency
(``pip install "graphite-features[viz]"``); it is imported only when a picture is drawn.

Views: ``"xy"``, ``"xz"`` and ``"yz"`` are orthographic projections onto two coordinate axes
(``"xy"`` looks along z, i.e. from the camera for an RGB-D fragment); ``"auto"`` (default) picks
the projection that drops the axis along which the (target) cloud spreads least, a top-down view
for a room scan; ``"3d"`` is a 3-D scatter seen from ``elev``/``azim`` degrees. Point scatter
reads better flat than in 3-D, hence the default. Axes always share one scale (equal aspect) and
are labelled in ``units`` (default metres).

:func:`show_open3d` is the only function that opens a window, and only when a display exists.
"""

from __future__ import annotations

import functools
import os
import sys
from pathlib import Path

import numpy as np

from .errors import GraphiteError, InvalidArgumentError, check_positive_int, check_transformation
from .io.conversion import as_point_set

__all__ = [
    "DisplayError",
    "VIEWS",
    "descriptor_colors",
    "plot_descriptor_colors",
    "plot_keypoints",
    "plot_registration",
    "show_open3d",
]

#: Accepted values of the ``view`` argument.
VIEWS = ("auto", "3d", "xy", "xz", "yz")
#: Colours of source and target (Okabe-Ito orange and blue: distinct for colour-blind readers too).
SOURCE_COLOR, TARGET_COLOR = "#E69F00", "#0072B2"
_CLOUD_GREY = "#b4b4b4"
_AXIS = {"x": 0, "y": 1, "z": 2}


class DisplayError(GraphiteError, RuntimeError):
    """:func:`show_open3d` was called where no display is available (headless machine, SSH, CI)."""


def _matplotlib():
    """Import matplotlib's Figure and Agg canvas lazily, with an install hint when it is missing."""
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as exc:
        raise ImportError(
            "graphite_features.viz needs matplotlib: pip install \"graphite-features[viz]\" "
            "(or pip install matplotlib)"
        ) from exc
    return Figure, FigureCanvasAgg


@functools.lru_cache(maxsize=1)
def supported_image_formats() -> tuple[str, ...]:
    """File suffixes (without the dot) that the ``plot_*`` functions can write."""
    Figure, FigureCanvasAgg = _matplotlib()
    return tuple(sorted(FigureCanvasAgg(Figure()).get_supported_filetypes()))


def check_image_path(path: str | os.PathLike) -> Path:
    """Validate an output picture path (its suffix names a format matplotlib writes).

    Call it before long work so a typo fails at once. Returns the path as a ``Path``.

    Raises:
        InvalidArgumentError: no suffix, or one matplotlib cannot write.
        ImportError: matplotlib is not installed.
    """
    path = Path(path)
    formats = supported_image_formats()
    suffix = path.suffix.lower().lstrip(".")
    if suffix not in formats:
        raise InvalidArgumentError(
            f"picture path {str(path)!r} must end with one of {', '.join('.' + f for f in formats)}")
    return path


def _save(fig, path: Path, dpi: int) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    return path


def _check_view(view: str) -> str:
    if view not in VIEWS:
        raise InvalidArgumentError(f"view must be one of {VIEWS}, got {view!r}")
    return view


def auto_view(points: np.ndarray) -> str:
    """The projection that drops the coordinate axis along which ``points`` (N, 3) spread least.

    For a room scan or an RGB-D fragment that is a top-down (or frontal) view, in which walls and
    furniture overlap least; for an object, its broadest silhouette.
    """
    keep = sorted(set(range(3)) - {int(np.argmin(points.std(axis=0)))})
    return "".join("xyz"[i] for i in keep)


def _points(data, name: str) -> np.ndarray:
    """(N, 3) float64 points of any supported cloud (normals dropped)."""
    return as_point_set(data, name=name, min_points=1).points


def _array(data, name: str, width: int | None) -> np.ndarray:
    arr = np.asarray(data, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[0] == 0 or (width is not None and arr.shape[1] != width):
        want = f"(N, {width})" if width else "(N, D)"
        raise InvalidArgumentError(f"{name} must be a non-empty {want} array, got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise InvalidArgumentError(f"{name} must hold finite numbers")
    return arr


def _subsample(points: np.ndarray, max_points: int, seed: int = 0) -> np.ndarray:
    """At most ``max_points`` rows, drawn without replacement by a seeded generator (order kept)."""
    if len(points) <= max_points:
        return points
    keep = np.sort(np.random.default_rng(seed).choice(len(points), max_points, replace=False))
    return points[keep]


def _transform(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    return points @ T[:3, :3].T + T[:3, 3]


def _limits(*clouds: np.ndarray, margin: float = 0.03) -> tuple[np.ndarray, float]:
    """Centre (3,) and half-width of one cube holding every cloud (shared, equal-aspect axes)."""
    allp = np.concatenate(clouds, axis=0)
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    half = 0.5 * float((hi - lo).max()) * (1 + margin)
    return 0.5 * (lo + hi), half if half > 0 else 1.0


class _Panel:
    """One axes in a given view, with shared limits; hides the 2-D / 3-D differences."""

    def __init__(self, fig, spec, view: str, centre: np.ndarray, half: float, units: str, elev: float, azim: float):
        self.view = view
        label = (lambda a: f"{a} [{units}]") if units else (lambda a: a)
        if view == "3d":
            import mpl_toolkits.mplot3d  # noqa: F401  (registers the 3-D projection)

            self.ax = fig.add_subplot(spec, projection="3d")
            self.ax.view_init(elev=elev, azim=azim)
            for set_lim, c in zip((self.ax.set_xlim, self.ax.set_ylim, self.ax.set_zlim), centre):
                set_lim(c - half, c + half)
            self.ax.set_box_aspect((1, 1, 1))
            self.ax.set_xlabel(label("x"))
            self.ax.set_ylabel(label("y"))
            self.ax.set_zlabel(label("z"))
            self.ax.tick_params(labelsize=7)
        else:
            self.axes = (_AXIS[view[0]], _AXIS[view[1]])
            self.ax = fig.add_subplot(spec)
            i, j = self.axes
            self.ax.set_xlim(centre[i] - half, centre[i] + half)
            self.ax.set_ylim(centre[j] - half, centre[j] + half)
            self.ax.set_aspect("equal")
            self.ax.set_xlabel(label(view[0]))
            self.ax.set_ylabel(label(view[1]))
            self.ax.grid(True, linewidth=0.3, alpha=0.5)
            self.ax.tick_params(labelsize=8)

    def scatter(self, points: np.ndarray, **kwargs):
        if self.view == "3d":
            return self.ax.scatter(points[:, 0], points[:, 1], points[:, 2], depthshade=False, **kwargs)
        i, j = self.axes
        return self.ax.scatter(points[:, i], points[:, j], **kwargs)


def _marker_size(n: int) -> float:
    """Scatter marker area (pt^2) that keeps ~n points readable without blotting."""
    return float(np.clip(15000.0 / max(n, 1), 0.5, 8.0))


def _legend_handle(color: str, label: str):
    from matplotlib.lines import Line2D

    return Line2D([], [], marker="o", linestyle="", markersize=7, color=color, label=label)


def plot_registration(
    source,
    target,
    transformation,
    path: str | os.PathLike,
    title: str | None = None,
    max_points: int = 20000,
    *,
    view: str = "auto",
    units: str = "m",
    elev: float = 25.0,
    azim: float = -60.0,
    dpi: int = 100,
) -> Path:
    """Before / after picture of a registration: source (orange) and target (blue) in two panels.

    The left panel shows the clouds as given, the right one the source moved by
    ``transformation``. Both panels share the same axis limits and an equal aspect, so
    misalignment reads directly.

    Args:
        source, target: any supported clouds (Open3D clouds, (N, 3)/(N, 6) arrays, file paths, ...).
        transformation: (4, 4) matrix mapping source into target, or a ``RegistrationResult``.
        path: output picture (format from the suffix, e.g. ``.png``); parent folders are created.
        title: optional figure title.
        max_points: at most this many points per cloud are drawn (seeded random subset).
        view: "auto" (default), "xy", "xz", "yz" or "3d" (see the module docstring).
        units: unit of the coordinates, shown in the axis labels ("" for none).
        elev, azim: 3-D camera angles in degrees.
        dpi: resolution of raster formats.

    Returns:
        ``path`` as a ``Path``.

    Raises:
        InvalidPointCloudError: a cloud is empty or malformed. InvalidArgumentError: a bad
        transformation, view, path suffix or ``max_points``. ImportError: matplotlib missing.
    """
    path = check_image_path(path)
    view = _check_view(view)
    max_points = check_positive_int("max_points", max_points)
    T = check_transformation(transformation)
    src = _subsample(_points(source, "source"), max_points, seed=0)
    tgt = _subsample(_points(target, "target"), max_points, seed=1)
    moved = _transform(src, T)
    view = auto_view(tgt) if view == "auto" else view
    centre, half = _limits(src, tgt, moved)
    Figure, FigureCanvasAgg = _matplotlib()
    fig = Figure(figsize=(11, 5.4), layout="constrained")
    FigureCanvasAgg(fig)
    size = _marker_size(max(len(src), len(tgt)))
    for col, (name, shown) in enumerate((("before registration", src), ("after registration", moved))):
        panel = _Panel(fig, 121 + col, view, centre, half, units, elev, azim)
        panel.scatter(tgt, s=size, c=TARGET_COLOR, alpha=0.45, linewidths=0, rasterized=True)
        panel.scatter(shown, s=size, c=SOURCE_COLOR, alpha=0.45, linewidths=0, rasterized=True)
        panel.ax.set_title(name, fontsize=11)
    fig.legend(handles=[_legend_handle(SOURCE_COLOR, f"source ({len(src)} points)"),
                        _legend_handle(TARGET_COLOR, f"target ({len(tgt)} points)")],
               loc="outside lower center", ncol=2, frameon=False)
    if title:
        fig.suptitle(title, fontsize=12)
    return _save(fig, path, dpi)


def plot_keypoints(
    points,
    keypoints,
    scores,
    path: str | os.PathLike,
    *,
    title: str | None = None,
    max_points: int = 30000,
    view: str = "auto",
    units: str = "m",
    cmap: str = "viridis",
    vmin: float | None = None,
    vmax: float | None = None,
    elev: float = 25.0,
    azim: float = -60.0,
    dpi: int = 100,
) -> Path:
    """The cloud in light grey with its keypoints coloured by saliency score, and a "score" colorbar.

    Args:
        points: the described cloud (any supported type); drawn grey, at most ``max_points``.
        keypoints: (S, 3) keypoint coordinates (e.g. ``GraphiteFeatures.keypoints``), same units.
        scores: (S,) scores (``GraphiteFeatures.scores``, in [0, 1]).
        path: output picture (format from the suffix); parent folders are created.
        title: optional title.
        max_points: cap on grey cloud points drawn (seeded random subset); keypoints are all drawn.
        view, units, elev, azim, dpi: as in :func:`plot_registration`.
        cmap: matplotlib colormap name for the scores.
        vmin, vmax: score range of the colormap (default: the scores' own range; pass 0 and 1
            to compare pictures of different clouds on one scale).

    Returns:
        ``path`` as a ``Path``.

    Raises:
        InvalidArgumentError: shapes disagree ((S, 3) keypoints and (S,) scores), non-finite
        values, bad view or path suffix. InvalidPointCloudError: bad cloud. ImportError: no matplotlib.
    """
    path = check_image_path(path)
    view = _check_view(view)
    cloud = _subsample(_points(points, "points"), check_positive_int("max_points", max_points))
    kp = _array(keypoints, "keypoints", 3)
    sc = np.asarray(scores, dtype=np.float64).reshape(-1)
    if sc.shape != (len(kp),) or not np.isfinite(sc).all():
        raise InvalidArgumentError(f"scores must be {len(kp)} finite numbers (one per keypoint), got shape {np.shape(scores)}")
    view = auto_view(cloud) if view == "auto" else view
    centre, half = _limits(cloud, kp)
    Figure, FigureCanvasAgg = _matplotlib()
    fig = Figure(figsize=(7.5, 6.2), layout="constrained")
    FigureCanvasAgg(fig)
    panel = _Panel(fig, 111, view, centre, half, units, elev, azim)
    panel.scatter(cloud, s=_marker_size(len(cloud)), c=_CLOUD_GREY, alpha=0.7, linewidths=0, rasterized=True)
    order = np.argsort(sc, kind="stable")  # most salient drawn last, on top
    kp_size = float(np.clip(4000.0 / len(kp), 6.0, 40.0))
    art = panel.scatter(kp[order], s=kp_size, c=sc[order], cmap=cmap, vmin=vmin, vmax=vmax,
                        edgecolors="black", linewidths=0.25)
    bar = fig.colorbar(art, ax=panel.ax, shrink=0.75, pad=0.08 if view == "3d" else 0.02)
    bar.set_label("score")
    panel.ax.legend(handles=[_legend_handle(_CLOUD_GREY, f"cloud ({len(cloud)} points)"),
                             _legend_handle("#21918c", f"keypoints ({len(kp)}), colour = score")],
                    loc="upper left", fontsize=8, framealpha=0.8)
    panel.ax.set_title(title or "Graphite keypoints coloured by score", fontsize=11)
    return _save(fig, path, dpi)


def descriptor_colors(descriptors) -> np.ndarray:
    """Map (N, D) descriptors to (N, 3) RGB in [0, 1] by PCA onto their first three components.

    The components share one scale: 0.5 +- the 99th percentile of their absolute values maps to
    [0, 1] (beyond is clipped), so colour distances follow descriptor distances in that subspace
    and a component that is mostly noise stays near mid-grey instead of being stretched to full
    range. Similar descriptors get similar colours.

    Raises:
        InvalidArgumentError: not a non-empty (N, D) finite array.
    """
    d = _array(descriptors, "descriptors", None)
    centred = d - d.mean(axis=0)
    rgb = np.full((len(d), 3), 0.5)
    if len(d) < 2 or not np.abs(centred).max() > 0:
        return rgb  # no spread: every descriptor the same colour
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    comps = centred @ vt[:3].T  # (N, min(3, D, N))
    scale = float(np.percentile(np.abs(comps), 99))
    rgb[:, :comps.shape[1]] = np.clip(0.5 + 0.5 * comps / (scale if scale > 0 else 1.0), 0.0, 1.0)
    return rgb


def plot_descriptor_colors(
    points,
    descriptors,
    path: str | os.PathLike,
    *,
    title: str | None = None,
    caption: str | None = None,
    view: str = "auto",
    units: str = "m",
    elev: float = 25.0,
    azim: float = -60.0,
    dpi: int = 100,
) -> Path:
    """Points coloured by their descriptors: the first three PCA components become red, green, blue.

    The picture of the Graphite paper's supplementary material: points with similar colour have
    similar descriptors, so repeated structures (edges, corners, planes) show as colour patterns.

    Args:
        points: (N, 3) positions of the descriptors (e.g. keypoints or seed points), or any
            supported cloud with exactly N points.
        descriptors: (N, D) descriptors, row i belonging to point i.
        path: output picture (format from the suffix); parent folders are created.
        title: optional title. caption: text under the picture (default explains the colours).
        view, units, elev, azim, dpi: as in :func:`plot_registration`.

    Returns:
        ``path`` as a ``Path``.

    Raises:
        InvalidArgumentError: descriptors are not (N, D) with N = len(points), or non-finite;
        bad view or path suffix. InvalidPointCloudError: bad points. ImportError: no matplotlib.
    """
    path = check_image_path(path)
    view = _check_view(view)
    pts = _points(points, "points")
    desc = _array(descriptors, "descriptors", None)
    if len(desc) != len(pts):
        raise InvalidArgumentError(f"descriptors must have one row per point: {len(pts)} points, {len(desc)} rows")
    rgb = descriptor_colors(desc)
    view = auto_view(pts) if view == "auto" else view
    centre, half = _limits(pts)
    Figure, FigureCanvasAgg = _matplotlib()
    fig = Figure(figsize=(7.0, 6.4), layout="constrained")
    FigureCanvasAgg(fig)
    panel = _Panel(fig, 111, view, centre, half, units, elev, azim)
    panel.scatter(pts, s=float(np.clip(16000.0 / len(pts), 3.0, 30.0)), c=rgb, linewidths=0, rasterized=True)
    panel.ax.set_title(title or f"{desc.shape[1]}-d descriptors as colours ({len(pts)} points)", fontsize=11)
    fig.text(0.5, 0.01, caption or ("colour = first 3 principal components of the descriptors (R, G, B); "
                                    "similar colour = similar descriptor"),
             ha="center", va="bottom", fontsize=9, style="italic", wrap=True)
    fig.get_layout_engine().set(rect=(0, 0.05, 1, 0.95))
    return _save(fig, path, dpi)


def display_available() -> bool:
    """True when a window can be opened: Windows and macOS, or an X11 / Wayland display on Linux."""
    if sys.platform.startswith("win") or sys.platform == "darwin":
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def show_open3d(*geometries, window_name: str = "graphite_features", colors=None) -> None:
    """Open Open3D's interactive viewer on the given clouds (blocks until the window is closed).

    Only call it when you want a window: the ``plot_*`` functions are the off-screen choice.

    Args:
        *geometries: Open3D geometries (drawn as given) or clouds of any supported type (arrays,
            file paths, ...), which are converted and painted ``colors[i]``.
        window_name: window title.
        colors: RGB triples in [0, 1] for the converted clouds (default orange, blue, grey, ...).

    Raises:
        DisplayError: no display (``DISPLAY`` / ``WAYLAND_DISPLAY`` unset on Linux): use
            :func:`plot_registration` and friends to write pictures instead.
        InvalidArgumentError: nothing to show.
    """
    if not geometries:
        raise InvalidArgumentError("show_open3d needs at least one geometry")
    if not display_available():
        raise DisplayError(
            "show_open3d needs a display, but DISPLAY/WAYLAND_DISPLAY is not set (headless machine, SSH or CI); "
            "write a picture with graphite_features.viz.plot_registration / plot_keypoints instead")
    import open3d as o3d

    from .io.conversion import to_legacy_point_cloud

    palette = list(colors) if colors is not None else [(0.90, 0.62, 0.0), (0.0, 0.45, 0.70), (0.6, 0.6, 0.6)]
    shown = []
    for i, g in enumerate(geometries):
        if isinstance(g, o3d.geometry.Geometry):
            shown.append(g)
            continue
        ps = as_point_set(g, name=f"geometries[{i}]")
        pcd = to_legacy_point_cloud(ps.points, ps.normals)
        pcd.paint_uniform_color(palette[i % len(palette)])
        shown.append(pcd)
    o3d.visualization.draw_geometries(shown, window_name=window_name)
