"""Evaluation protocols: DCP-style object registration on real meshes, 3DMatch pairs.

Object protocol (after ``WangYueFt/dcp`` ``data.py``; see ``ECOSYSTEM.md`` section 4):

* meshes are normalised with :func:`graphite_train.meshes.load_unit_mesh` (bounding-box centre at the
  origin, farthest vertex on the unit sphere, like ModelNet40's unit-sphere
  objects);
* a pose is drawn with :func:`dcp_pose`: each Euler angle uniform in
  ``[0, 45]`` degrees, ``R = Rx @ Ry @ Rz``, ``t`` uniform in ``[-0.5, 0.5]^3``;
* :func:`make_object_pair` samples ``num_points`` surface points for the source
  and (by default) an *independent* resample for the target, maps the target
  with ``T_gt``, optionally adds clipped gaussian noise **to the target only**
  and permutes both clouds.

Differences from DCP that tables must state:

* DCP uses the first 1024 of ModelNet40's 2048 pre-sampled points for *both*
  clouds, so source and target are the same points (exact correspondences). The
  default here (``resample_target=True``) is stricter: the target is an
  independent surface sample. ``resample_target=False`` reproduces DCP's shared
  points.
* DCP's gaussian noise (sigma 0.01, clip 0.05) is applied once to the base cloud,
  so both clouds carry identical noise. Here noise is added to the target only,
  which is stricter.
* The optional plane crop follows RPM-Net (``keep_ratio=0.7``), but by default
  it oversamples first so that each cropped cloud still has ``num_points``
  points (RPM-Net keeps 717 of 1024); ``keep_num_points=False`` gives the
  RPM-Net count.

Everything is deterministic given a :class:`numpy.random.Generator` (or seed).
"""

from __future__ import annotations

import hashlib
import math
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from graphite_features.errors import check_transformation
from graphite_train.meshes import load_unit_mesh

__all__ = [
    "ObjectPair",
    "dcp_pose",
    "crop_by_plane",
    "make_object_pair",
    "iter_object_pairs",
    "load_3dmatch_pair",
]

PathLike = str | Path
RngLike = np.random.Generator | int | np.random.SeedSequence | None

# --------------------------------------------------------------------------- poses
def dcp_pose(
    rng: RngLike, max_angle_deg: float = 45.0, max_translation: float = 0.5
) -> tuple[np.ndarray, np.ndarray]:
    """Draw a random rigid transform following the DCP protocol.

    The three angles are drawn in DCP's order (x, then y, then z), each uniform
    in ``[0, max_angle_deg]``; ``R = Rx @ Ry @ Rz`` (equal to scipy
    ``Rotation.from_euler('zyx', [az, ay, ax])``); then ``t`` uniform in
    ``[-max_translation, max_translation]^3``.

    Args:
        rng: A :class:`numpy.random.Generator` (advanced in place) or a seed for
            :func:`numpy.random.default_rng`.
        max_angle_deg: Upper bound of every Euler angle in degrees (45 = DCP's
            ``pi / 4``).
        max_translation: Half-width of the translation box (input units).

    Returns:
        ``(T, euler_deg)``: ``T`` of shape ``(4, 4)`` (float64), and the sampled
        angles in degrees, shape ``(3,)``, ordered ``(z, y, x)`` like DCP's
        ``euler_ab`` and ``as_euler('zyx')``.

    Raises:
        ValueError: On negative bounds.
    """
    if max_angle_deg < 0 or max_translation < 0:
        raise ValueError("max_angle_deg and max_translation must be non-negative")
    gen = np.random.default_rng(rng)
    ax, ay, az = np.radians(gen.uniform(0.0, max_angle_deg, size=3))
    t = gen.uniform(-max_translation, max_translation, size=3)
    cx, sx, cy, sy, cz, sz = np.cos(ax), np.sin(ax), np.cos(ay), np.sin(ay), np.cos(az), np.sin(az)
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, cx, -sx], [0.0, sx, cx]])
    Ry = np.array([[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]])
    Rz = np.array([[cz, -sz, 0.0], [sz, cz, 0.0], [0.0, 0.0, 1.0]])
    T = np.eye(4)
    T[:3, :3] = Rx @ Ry @ Rz
    T[:3, 3] = t
    return T, np.degrees(np.array([az, ay, ax]))


# --------------------------------------------------------------------------- pairs
@dataclass
class ObjectPair:
    """A source/target pair for object registration.

    Attributes:
        source: Source points, shape ``(N, 3)``, float64, unit-sphere units.
        target: Target points, shape ``(N', 3)`` (``N' == N`` unless
            ``keep_num_points=False`` with a crop), float64, in the target frame.
        T_gt: Ground-truth transform, shape ``(4, 4)``, mapping source-frame
            coordinates into the target frame: ``target ~ R @ source + t``.
        euler_deg: Sampled rotation angles in degrees, shape ``(3,)``, ordered
            ``(z, y, x)`` (DCP ``euler_ab``).
    """

    source: np.ndarray
    target: np.ndarray
    T_gt: np.ndarray
    euler_deg: np.ndarray

    @property
    def R_gt(self) -> np.ndarray:
        """Ground-truth rotation, shape ``(3, 3)``."""
        return self.T_gt[:3, :3]

    @property
    def t_gt(self) -> np.ndarray:
        """Ground-truth translation, shape ``(3,)``."""
        return self.T_gt[:3, 3]


def crop_by_plane(points: np.ndarray, rng: RngLike, keep_ratio: float) -> np.ndarray:
    """Keep the fraction of points on one side of a random plane (RPM-Net crop).

    The plane passes through the centroid of ``points`` with a normal drawn
    uniformly on the sphere; the ``round(keep_ratio * N)`` points with the
    largest signed distance to it are kept, in their original order.

    Args:
        points: Points, shape ``(N, 3)``.
        rng: Generator (advanced in place) or seed.
        keep_ratio: Fraction to keep, in ``(0, 1]``.

    Returns:
        The kept points, shape ``(round(keep_ratio * N), 3)`` (at least 1).

    Raises:
        ValueError: On bad shapes or ``keep_ratio`` outside ``(0, 1]``.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] == 0:
        raise ValueError(f"points must have shape (N, 3) with N >= 1; got {pts.shape}")
    if not 0.0 < keep_ratio <= 1.0:
        raise ValueError(f"keep_ratio must be in (0, 1]; got {keep_ratio}")
    gen = np.random.default_rng(rng)
    normal = gen.normal(size=3)
    normal /= np.linalg.norm(normal)
    signed = (pts - pts.mean(axis=0)) @ normal
    n_keep = max(1, int(round(keep_ratio * pts.shape[0])))
    keep = np.sort(np.argsort(-signed, kind="stable")[:n_keep])
    return pts[keep]


def _sample_surface(mesh: trimesh.Trimesh, count: int, gen: np.random.Generator) -> np.ndarray:
    seed = int(gen.integers(0, 2**32))
    pts, _ = trimesh.sample.sample_surface(mesh, count, seed=seed)
    return np.asarray(pts, dtype=np.float64)


def _subsample(points: np.ndarray, count: int, gen: np.random.Generator) -> np.ndarray:
    if points.shape[0] <= count:
        return points
    idx = np.sort(gen.choice(points.shape[0], size=count, replace=False))
    return points[idx]


def make_object_pair(
    mesh: trimesh.Trimesh,
    rng: RngLike,
    num_points: int = 1024,
    noise_sigma: float = 0.0,
    noise_clip: float = 0.05,
    resample_target: bool = True,
    crop_ratio: float | None = None,
    *,
    max_angle_deg: float = 45.0,
    max_translation: float = 0.5,
    keep_num_points: bool = True,
) -> ObjectPair:
    """Build one DCP-style registration pair from a (normalised) mesh.

    Steps, all driven by ``rng`` in this order: draw the pose with
    :func:`dcp_pose`; sample the source on the surface (area-uniform,
    :func:`trimesh.sample.sample_surface` with a seed drawn from ``rng``);
    sample the target independently (``resample_target=True``) or reuse the
    source sample; crop each side with its own random plane (if
    ``crop_ratio``); map the target with ``T_gt``; add gaussian noise of std
    ``noise_sigma`` clipped to ``+-noise_clip`` to the **target only**; permute
    both clouds independently.

    Args:
        mesh: Mesh to sample, normally from :func:`load_unit_mesh`.
        rng: Generator (advanced in place) or seed.
        num_points: Points per cloud (DCP: 1024).
        noise_sigma: Std of the target noise (DCP's noisy setting: 0.01); 0 = none.
        noise_clip: Noise is clipped to ``[-noise_clip, noise_clip]`` per coordinate.
        resample_target: If True the target is an independent surface sample
            (no exact correspondences); if False it is the source sample
            transformed (DCP's shared points).
        crop_ratio: If given (e.g. 0.7), each cloud keeps this fraction of its
            points on one side of its own random plane through its centroid.
        max_angle_deg: Passed to :func:`dcp_pose`.
        max_translation: Passed to :func:`dcp_pose`.
        keep_num_points: With a crop, oversample ``ceil(num_points / crop_ratio)``
            points, crop, then subsample to exactly ``num_points`` (default); if
            False, sample ``num_points`` and crop to ``round(crop_ratio *
            num_points)`` (RPM-Net's 717 of 1024).

    Returns:
        An :class:`ObjectPair` with float64 clouds.

    Raises:
        ValueError: On invalid arguments.
    """
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError("mesh must be a non-empty trimesh.Trimesh")
    if int(num_points) != num_points or num_points < 1:
        raise ValueError(f"num_points must be a positive integer; got {num_points}")
    num_points = int(num_points)
    if noise_sigma < 0 or noise_clip < 0:
        raise ValueError("noise_sigma and noise_clip must be non-negative")
    if crop_ratio is not None and not 0.0 < crop_ratio <= 1.0:
        raise ValueError(f"crop_ratio must be in (0, 1] or None; got {crop_ratio}")

    gen = np.random.default_rng(rng)
    T, euler = dcp_pose(gen, max_angle_deg, max_translation)

    if crop_ratio is not None and keep_num_points:
        n_base = int(math.ceil(num_points / crop_ratio))
    else:
        n_base = num_points
    src = _sample_surface(mesh, n_base, gen)
    tgt = _sample_surface(mesh, n_base, gen) if resample_target else src.copy()

    if crop_ratio is not None:
        src = crop_by_plane(src, gen, crop_ratio)
        tgt = crop_by_plane(tgt, gen, crop_ratio)
        if keep_num_points:
            src = _subsample(src, num_points, gen)
            tgt = _subsample(tgt, num_points, gen)

    tgt = tgt @ T[:3, :3].T + T[:3, 3]
    if noise_sigma > 0:
        tgt = tgt + np.clip(noise_sigma * gen.standard_normal(tgt.shape), -noise_clip, noise_clip)

    src = src[gen.permutation(src.shape[0])]
    tgt = tgt[gen.permutation(tgt.shape[0])]
    return ObjectPair(source=src, target=tgt, T_gt=T, euler_deg=euler)


def _name_words(name: str) -> list[int]:
    digest = hashlib.sha256(name.encode("utf-8")).digest()
    return [int.from_bytes(digest[i : i + 4], "little") for i in range(0, 16, 4)]


def iter_object_pairs(
    mesh_paths: Sequence[PathLike],
    seed: int,
    pairs_per_mesh: int,
    *,
    on_error: str = "raise",
    **kwargs,
) -> Iterator[tuple[str, ObjectPair]]:
    """Yield deterministic object pairs for a list of meshes.

    Pair ``k`` of mesh ``name`` (file stem) uses its own generator seeded with
    ``SeedSequence([seed, *sha256(name)[:16], k])``, so a pair does not depend on
    the order of ``mesh_paths`` or on which other meshes are listed.

    Args:
        mesh_paths: Mesh files, loaded with :func:`load_unit_mesh`; yielded in
            this order.
        seed: Non-negative integer base seed.
        pairs_per_mesh: Number of pairs per mesh.
        on_error: ``"raise"`` (default) re-raises load errors; ``"warn"`` emits a
            :class:`UserWarning` and skips the mesh.
        **kwargs: Forwarded to :func:`make_object_pair` (``num_points``,
            ``noise_sigma``, ``crop_ratio``, ...).

    Yields:
        ``(mesh_name, ObjectPair)`` tuples.

    Raises:
        ValueError: On bad arguments or (with ``on_error="raise"``) unloadable meshes.
    """
    if on_error not in ("raise", "warn"):
        raise ValueError(f"on_error must be 'raise' or 'warn'; got {on_error!r}")
    if int(seed) != seed or seed < 0:
        raise ValueError(f"seed must be a non-negative integer; got {seed}")
    if int(pairs_per_mesh) != pairs_per_mesh or pairs_per_mesh < 0:
        raise ValueError(f"pairs_per_mesh must be a non-negative integer; got {pairs_per_mesh}")
    for path in mesh_paths:
        p = Path(path)
        try:
            mesh = load_unit_mesh(p)
        except (ValueError, FileNotFoundError) as exc:
            if on_error == "raise":
                raise
            warnings.warn(f"skipping mesh {p.name}: {exc}", UserWarning, stacklevel=2)
            continue
        words = _name_words(p.stem)
        for k in range(int(pairs_per_mesh)):
            gen = np.random.default_rng(np.random.SeedSequence([int(seed), *words, k]))
            yield p.stem, make_object_pair(mesh, gen, **kwargs)


# --------------------------------------------------------------------------- scans
def load_3dmatch_pair(folder: PathLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Load a 3DMatch fragment pair stored as ``src.npy``, ``ref.npy``, ``gt.npy``.

    Args:
        folder: Folder with ``src.npy`` (N, 3), ``ref.npy`` (M, 3) and ``gt.npy``
            (4, 4), e.g. ``shared/data/scans/3dmatch_pair``.

    Returns:
        ``(src, ref, T_gt)`` as float64 arrays: ``src`` (N, 3) and ``ref`` (M, 3)
        in metres, ``T_gt`` (4, 4) mapping ``src`` into ``ref``'s frame.

    Raises:
        FileNotFoundError: Naming the first missing file.
        ValueError: If an array has the wrong shape or non-finite values.
    """
    d = Path(folder)
    arrays = {}
    for name in ("src.npy", "ref.npy", "gt.npy"):
        f = d / name
        if not f.is_file():
            raise FileNotFoundError(f"3DMatch pair file missing: {f}")
        arrays[name] = np.asarray(np.load(f, allow_pickle=False), dtype=np.float64)
    src, ref, gt = arrays["src.npy"], arrays["ref.npy"], arrays["gt.npy"]
    for arr, name in ((src, "src.npy"), (ref, "ref.npy")):
        if arr.ndim != 2 or arr.shape[1] != 3 or arr.shape[0] == 0:
            raise ValueError(f"{name} must hold an (N, 3) array; got {arr.shape}")
    gt = check_transformation(gt, "gt.npy")
    for arr, name in ((src, "src.npy"), (ref, "ref.npy")):
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} contains NaN or inf values")
    return src, ref, gt
