"""Seeds, fixed-size patches with a validity mask, and the local reference frame (LRF).

Dimension letters: N points, S seeds/patches, P points per patch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from .errors import InvalidArgumentError
from .neighbours import PointIndex

SEED_METHODS = ("fps", "random")
#: Farthest-point sampling of ``count`` seeds runs on at most this many random points per seed:
#: its cost is N x count, and on a larger cloud a random subset that size covers it as well.
FPS_POOL_PER_SEED = 64


def check_seed_method(method: str) -> str:
    """``method`` if it is one of :data:`SEED_METHODS`, else InvalidArgumentError."""
    if method not in SEED_METHODS:
        raise InvalidArgumentError(f"seed_method must be one of {SEED_METHODS}, got {method!r}")
    return method


def farthest_point_seeds(points: np.ndarray, count: int, start: int = 0) -> np.ndarray:
    """Indices of ``count`` farthest-point samples of ``points`` (N, 3), starting at ``start``.

    Uses Open3D's C++ sampler, then maps the sampled coordinates back to indices.

    Returns:
        (count,) int64 indices into ``points``, all distinct.
    """
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    sampled = np.asarray(pcd.farthest_point_down_sample(count, start_index=int(start)).points)
    _, idx = cKDTree(points).query(sampled, k=1)
    idx = np.asarray(idx, dtype=np.int64)
    if len(np.unique(idx)) != len(idx):  # duplicated coordinates: keep order, fill with unused points
        seen, out = set(), []
        for i in idx:
            if i not in seen:
                seen.add(i)
                out.append(i)
        rest = np.setdiff1d(np.arange(len(points)), out)[: count - len(out)]
        idx = np.concatenate([np.asarray(out, dtype=np.int64), rest])
    return idx


def select_seeds(points: np.ndarray, seeds, *, default_count: int, method: str = "fps", rng_seed: int = 0) -> np.ndarray:
    """Resolve the ``seeds`` argument of the extractor into point indices.

    Args:
        points: (N, 3) float64 cloud.
        seeds: None (``default_count`` seeds, or every point if N is smaller), an int (that many
            seeds by ``method``), ``"all"`` (every point, in order), or a 1-D sequence of indices
            (used as given; duplicates are allowed and give identical rows).
        default_count: seed count when ``seeds`` is None.
        method: ``"fps"`` (farthest point; on a cloud of more than :data:`FPS_POOL_PER_SEED`
            points per seed, among that many random ones) or ``"random"`` (uniform without
            replacement).
        rng_seed: seeds the random choice and FPS's start point.

    Returns:
        (S,) int64 indices into ``points``.

    Raises:
        InvalidArgumentError: unknown method, count < 1, indices out of range or not integers.
    """
    n = len(points)
    check_seed_method(method)
    if isinstance(seeds, str):
        if seeds != "all":
            raise InvalidArgumentError(f"seeds must be None, an int, 'all' or indices, got {seeds!r}")
        return np.arange(n, dtype=np.int64)
    if seeds is None or (np.isscalar(seeds) and not isinstance(seeds, (bool, np.bool_))):
        count = default_count if seeds is None else seeds
        if not isinstance(count, (int, np.integer)) or count < 1:
            raise InvalidArgumentError(f"seeds as a count must be an integer >= 1, got {seeds!r}")
        if count >= n:
            return np.arange(n, dtype=np.int64)
        rng = np.random.default_rng(rng_seed)
        if method == "random":
            return np.sort(rng.choice(n, size=int(count), replace=False)).astype(np.int64)
        pool_size = FPS_POOL_PER_SEED * int(count)
        if n <= pool_size:
            return farthest_point_seeds(points, int(count), start=int(rng.integers(n)))
        pool = np.sort(rng.choice(n, size=pool_size, replace=False))
        return pool[farthest_point_seeds(points[pool], int(count), start=int(rng.integers(pool_size)))]
    idx = np.asarray(seeds)
    if idx.ndim != 1 or idx.size == 0:
        raise InvalidArgumentError(f"seeds as indices must be a non-empty 1-D sequence, got shape {idx.shape}")
    if not np.issubdtype(idx.dtype, np.integer):
        raise InvalidArgumentError(f"seeds as indices must be integers, got dtype {idx.dtype}")
    if idx.min() < 0 or idx.max() >= n:
        raise InvalidArgumentError(f"seed indices must lie in [0, {n - 1}], got range [{idx.min()}, {idx.max()}]")
    return idx.astype(np.int64)


def point_spacing(points: np.ndarray, tree: cKDTree | None = None) -> float:
    """Typical point spacing of a surface sample, in the cloud's units.

    1 / sqrt(surface density), the density taken from the median distance r8 to the 8th
    neighbour (8 points in a disc of radius r8): spacing = r8 * sqrt(pi / 8). It equals the grid
    step of a voxelised scan (within about 10 %) and the mean spacing of a randomly sampled
    surface, where the plain nearest-neighbour distance is only half of it.

    Args:
        points: (N, 3) float64, N >= 2 (up to 20,000 of them, drawn with a fixed seed, are queried).
        tree: a KD-tree on ``points``, if one is at hand.
    """
    sample = points if len(points) <= 20_000 else points[np.random.default_rng(0).choice(len(points), 20_000, replace=False)]
    dist, _ = (cKDTree(points) if tree is None else tree).query(sample, k=min(9, len(points)))
    return float(np.median(dist[:, -1])) * float(np.sqrt(np.pi / 8.0))


@dataclass(frozen=True)
class Patches:
    """Neighbourhoods of S seeds.

    Attributes:
        seeds: (S,) int64 seed indices into the cloud.
        index: (S, P) int64 member indices, sorted by distance to the seed; masked slots hold the seed.
        mask: (S, P) bool, True for real members. The first slot is always valid (the seed).
        radius: (S,) float64 patch radius used for scaling and LRF weights (cloud units).
    """

    seeds: np.ndarray
    index: np.ndarray
    mask: np.ndarray
    radius: np.ndarray

    @staticmethod
    def concat(parts: list[Patches]) -> Patches:
        """The patches of ``parts`` one after the other (all cut to the same width P)."""
        return Patches(*(np.concatenate([getattr(p, name) for p in parts]) for name in ("seeds", "index", "mask", "radius")))

    def take(self, rows: np.ndarray | None = None) -> Patches:
        """Patches ``rows`` (default all), cut to the widest of them: members are sorted by
        distance, so masked slots come last and trimming drops only padding."""
        rows = np.arange(len(self.seeds)) if rows is None else rows
        width = int(self.mask[rows].sum(axis=1).max())
        return Patches(self.seeds[rows], self.index[rows, :width], self.mask[rows, :width], self.radius[rows])


#: "spread" patches choose their members among at most this many times ``num_points`` nearest points,
SPREAD_POOL = 4
#: and among no fewer than this many, so patches of fewer members still spread over the whole ball
#: (a 0.4 m ball on a 2.5 cm surface grid holds about 800 points).
SPREAD_POOL_MIN = 900
#: Extra neighbours queried beyond a spread pool, so that points tied at its last rank all compete.
_SPREAD_TIE_MARGIN = 32


#: The quantised distance of a missed slot: above every distance within the radius (2^30 steps).
_MISSED = 2 ** 31 - 1


def _tie_stable_keys(dist: np.ndarray, index: np.ndarray, radius: float) -> np.ndarray:
    """Rows of a ball query (S, k) as sort keys, sorted: distance quantised to 2^-30 radii, ties by point index.

    Scans quantised on a grid hold many equidistant neighbours, and a search orders them by the
    last bits of their distances, which a change of units or a translation moves; the spread
    members are picked by rank, so they would change with the units. The quantised order does not.

    Returns:
        (S, k) int64 keys, each row ascending: the quantised distance (:data:`_MISSED` for an
        unused slot, sorted last) in the high 32 bits, the point index in the low 32
        (:func:`_decode_keys` splits them).
    """
    # Distances reach at most the radius (2^30 steps) and misses (inf) clip to _MISSED; the key is < 2^63.
    q = np.multiply(dist, 2.0 ** 30 / radius)
    np.rint(q, out=q)
    np.minimum(q, _MISSED, out=q)
    keys = q.astype(np.int64)
    keys <<= 32
    keys |= index
    # The rows come nearly sorted (nearest first), which the stable sort (timsort) exploits.
    keys.sort(axis=1, kind="stable")
    return keys


def _decode_keys(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Point indices (int64) and found flags (bool, False for unused slots) of :func:`_tie_stable_keys` keys."""
    return keys & 0xFFFFFFFF, (keys >> 32) < _MISSED


def gather_patches(tree: cKDTree | PointIndex, points: np.ndarray, seeds: np.ndarray, radius: float | None, num_points: int,
                   *, workers: int = -1, sampling: str = "nearest") -> Patches:
    """Cut a patch of at most ``num_points`` points within ``radius`` around each seed.

    ``sampling="nearest"`` keeps the nearest points. ``"spread"`` keeps points spread over the
    ball: of the c points inside it (at most ``max(SPREAD_POOL * num_points, SPREAD_POOL_MIN)``
    nearest are considered),
    the members are those of distance ranks round(j (c - 1) / (n - 1)), j = 0..n-1, so the seed
    and the farthest point are always in and, on a surface, the members cover the whole disc as
    evenly as the cloud does (the paper's "n points inside the radius", without randomness).
    Short patches are masked, never filled with points from outside the ball. With
    ``radius=None`` the patch is the ``num_points`` nearest neighbours (either sampling) and its
    radius is the distance to the farthest of them.

    Args:
        tree: KD-tree (or a :class:`~graphite_features.neighbours.PointIndex`, which keeps its
            ball-search index between calls) built on ``points``.
        points: (N, 3) float64 cloud.
        seeds: (S,) int64 indices.
        radius: ball radius, or None for pure kNN patches.
        num_points: P.
        workers: threads of a nearest-neighbour query (-1: every core); ball queries run on
            Open3D's thread count.
    """
    return gather_patches_at_radii(tree, points, seeds, [radius], num_points, workers=workers, sampling=sampling)[0]


def gather_patches_at_radii(tree: cKDTree | PointIndex, points: np.ndarray, seeds: np.ndarray, radii, num_points: int,
                            *, workers: int = -1, sampling: str = "nearest") -> list[Patches]:
    """:func:`gather_patches` at each radius of ``radii``, from one neighbour search.

    For spread patches the search runs once, at the largest radius: a smaller ball's pool is the
    prefix of that answer within its radius (the answer holds the nearest points first, and a
    smaller ball's pool holds no more of them), and the pool is cut after the tie-stable sort, so
    each patch is the one :func:`gather_patches` cuts alone. Nearest-point patches keep the first
    ``num_points`` in the search's own order of tied points, which depends on the radius searched,
    so they are searched once per radius.

    Args:
        radii: one or more ball radii (cloud units), or ``[None]`` for kNN patches.
        the rest: as :func:`gather_patches`.

    Returns:
        one :class:`Patches` per radius, in the order of ``radii``.
    """
    radii = list(radii)
    if any(r is None for r in radii):
        if len(radii) != 1:
            raise InvalidArgumentError("nearest-neighbour patches (radius None) have one radius only")
        k = min(num_points, len(points))
        dist, index = (tree.tree if isinstance(tree, PointIndex) else tree).query(points[seeds], k=k, workers=workers)
        return [_cut_patches(dist, index, seeds, None, num_points, pool=None)]
    spread = sampling == "spread"
    if not spread and len(radii) > 1:
        return [gather_patches_at_radii(tree, points, seeds, [r], num_points, workers=workers, sampling=sampling)[0] for r in radii]
    pool = min(max(num_points * SPREAD_POOL, SPREAD_POOL_MIN), len(points)) if spread else None
    # A spread pool is cut after the tie-stable sort, so points tied at its last rank are chosen by
    # index, not by the search's internal order (which differs between libraries and with the units).
    queried = min(pool + _SPREAD_TIE_MARGIN, len(points)) if spread else min(num_points, len(points))
    search = tree if isinstance(tree, PointIndex) else PointIndex(points, tree)
    widest = max(radii)
    dist, index = search.ball(points[seeds], widest * (1 + 1e-9), queried)
    out = []
    for r in radii:
        if r == widest:
            out.append(_cut_patches(dist, index, seeds, r, num_points, pool=pool))
            continue
        inside = dist <= r * (1 + 1e-9)
        out.append(_cut_patches(np.where(inside, dist, np.inf), np.where(inside, index, len(points)), seeds, r,
                                num_points, pool=pool))
    return out


def _cut_patches(dist: np.ndarray, index: np.ndarray, seeds: np.ndarray, radius: float | None, num_points: int,
                 pool: int | None) -> Patches:
    """Patches from a neighbour search's answer, (S, k) nearest first with inf / N in unused slots;
    ``pool``: the spread pool's size, None for the nearest ``num_points``."""
    dist = np.asarray(dist, dtype=np.float64).reshape(len(seeds), -1)
    index = np.asarray(index, dtype=np.int64).reshape(len(seeds), -1)  # shared between radii: read, never written
    mask = np.isfinite(dist)
    if pool is not None and pool > num_points:
        keys = _tie_stable_keys(dist, index, radius)
        count = np.minimum(mask.sum(axis=1), pool)  # found points sort first: the pool holds this many
        ranks = np.floor(np.arange(num_points)[None, :] * ((count - 1) / (num_points - 1))[:, None] + 0.5).astype(np.int64)
        ranks = np.where((count > num_points)[:, None], ranks, np.arange(num_points)[None, :])
        index, mask = _decode_keys(np.take_along_axis(keys, ranks, axis=1))
    index = np.where(mask, index, seeds[:, None])
    # The seed must be the patch's centre node; duplicated coordinates could put another index first.
    index[:, 0] = seeds
    mask[:, 0] = True
    if radius is None:
        patch_radius = np.maximum(dist.max(axis=1), 1e-12)
    else:
        patch_radius = np.full(len(seeds), float(radius))
    return Patches(seeds=seeds, index=index, mask=mask, radius=patch_radius)


def local_reference_frames(rel: np.ndarray, mask: np.ndarray, radius: np.ndarray, frame: str = "shot",
                           towards: np.ndarray | None = None) -> np.ndarray:
    """Local reference frame of each patch, by one of two rules.

    Both weight the members by (R - d_i) and take z as the smallest-variance axis of the weighted
    covariance. ``"shot"`` takes x as the largest-variance axis and signs each axis so that the
    weighted majority of points lie on its positive side (SHOT). ``"toldi"`` takes x as the sum of
    the members' projections on the tangent plane weighted by (R - d_i)^2 h_i^2 (h: height over
    the plane; TOLDI, Yang et al. 2017), which stays put on the near-planar patches where the two
    largest variances are close; its x falls back to the largest-variance axis on exactly flat
    patches. ``"axial"`` has the z of ``"toldi"`` and the x of ``"shot"`` (its networks never see
    x: :func:`graphite_features.network.azimuth_invariant_features`). With ``towards`` z points to
    that side; without it, ``"shot"`` votes and the others point z away from the patch's bulk (the
    outside of a convex patch, as a sensor sees it).

    Args:
        rel: (S, P, 3) float64 member positions relative to their seed.
        mask: (S, P) bool validity.
        radius: (S,) patch radii.
        frame: ``"shot"``, ``"toldi"`` or ``"axial"``.
        towards: optional (S, 3) vectors from each seed to the sensor (viewpoint - seed).

    Returns:
        (S, 3, 3) float64 rotation matrices whose columns are the x, y, z axes (world frame),
        so ``rel @ frames`` expresses points in the LRF.
    """
    d = np.linalg.norm(rel, axis=2)
    w = np.where(mask, np.clip(radius[:, None] - d, 0.0, None) + 1e-6 * radius[:, None], 0.0)
    cov = np.matmul((rel * w[..., None]).transpose(0, 2, 1), rel) / w.sum(axis=1)[:, None, None]
    _, vecs = np.linalg.eigh(cov)  # ascending eigenvalues
    x, z = vecs[..., 2], vecs[..., 0]
    if towards is not None:
        z = z * np.where(np.einsum("si,si->s", z, towards) < 0, -1.0, 1.0)[:, None]
    elif frame == "shot":
        z = z * _majority_sign(rel, w, z)[:, None]
    else:
        z = z * np.where((w * np.matmul(rel, z[:, :, None])[..., 0]).sum(axis=1) > 0, -1.0, 1.0)[:, None]
    if frame != "toldi":
        x = x * _majority_sign(rel, w, x)[:, None]
    else:
        h = np.matmul(rel, z[:, :, None])[..., 0]  # (S, P)
        weight = (w * h) ** 2
        tangent = (rel * weight[..., None]).sum(axis=1) - (weight * h).sum(axis=1)[:, None] * z
        size = np.linalg.norm(tangent, axis=1)
        flat = size <= 1e-9 * radius * weight.sum(axis=1)  # exactly planar (or symmetric) patches
        x = np.where(flat[:, None], x * _majority_sign(rel, w, x)[:, None], tangent / np.maximum(size, 1e-300)[:, None])
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=2)


def _majority_sign(rel: np.ndarray, w: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """+1 where the weighted majority of points project positively on ``axis``, else -1. (S,)"""
    proj = np.matmul(rel, axis[:, :, None])[..., 0]
    vote = (w * np.sign(proj)).sum(axis=1)
    # Break exact ties (symmetric patches) by the third moment, then default to +1.
    tie = np.flatnonzero(np.abs(vote) < 1e-12 * w.sum(axis=1))
    if len(tie):  # rare: computing the moment only there saves ~40 % of the LRF time
        vote[tie] = (w[tie] * proj[tie] ** 3).sum(axis=1)
    return np.where(vote < 0, -1.0, 1.0)


def canonical_node_features(points: np.ndarray, normals: np.ndarray, patches: Patches, frame: str = "shot",
                            viewpoint: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Node features (x, y, z, a, b, c) of every patch in its canonical frame.

    Positions are centred on the seed, rotated into the LRF and divided by the patch radius
    (so they lie in the unit ball). Normals are rotated with them and flipped to have a
    non-negative z component, which makes the features independent of the input normals' signs.

    Args:
        points: (N, 3) float64; normals: (N, 3) float64 unit; patches: from :func:`gather_patches`.
        frame: the LRF rule (:func:`local_reference_frames`).
        viewpoint: optional (3,) sensor position in the points' coordinates; z then faces it.

    Returns:
        features (S, P, 6) float32 (zeros in masked slots) and frames (S, 3, 3) float64.
    """
    seeds = points[patches.seeds]
    rel = points[patches.index] - seeds[:, None, :]  # (S, P, 3)
    rel[~patches.mask] = 0.0
    towards = None if viewpoint is None else np.asarray(viewpoint, dtype=np.float64)[None, :] - seeds
    frames = local_reference_frames(rel, patches.mask, patches.radius, frame, towards)
    xyz = np.matmul(rel, frames) / patches.radius[:, None, None]
    nrm = np.matmul(normals[patches.index], frames)
    nrm *= np.where(nrm[..., 2:3] < 0, -1.0, 1.0)
    feats = np.concatenate([xyz, nrm], axis=2).astype(np.float32)
    feats[~patches.mask] = 0.0
    return feats, frames

