"""The 3DMatch / 3DLoMatch benchmark on the redkitchen test fragments (validation only).

Protocol: the 60 fragments of 7-scenes-redkitchen at 2.5 cm (``cloud_bin_N.npy``), the official
pair lists ``3DMatch/gt.log`` (506 pairs) and ``3DLoMatch/gt.log`` (525). In ``gt.log`` a record
``i j n`` and a 4x4 matrix maps fragment j into fragment i's frame, so fragment j is the source
and fragment i the target. Each fragment gets 5000 random keypoints drawn with
``numpy.random.default_rng((KEYPOINT_SEED, N))`` (N the fragment number), the same for every
method; descriptors are computed at those keypoints on the whole fragment; each source keypoint is
matched to its nearest target descriptor (plain) and the mutual subset is kept as well; a match is
an inlier when the ground truth brings it within tau1 = 0.1 m; feature-match recall is the share of
pairs with an inlier ratio >= tau2 = 0.05; registration recall is the share of pairs that Open3D
correspondence RANSAC on the same keypoints and plain matches registers with RRE < 15 deg and
RTE < 0.3 m. FPFH's radius is swept and the radius with the highest 3DMatch FMR is reported
beside Graphite. With ``viewpoint=True`` both methods are told where the sensor is: each fragment
is in its first camera's frame, so at the origin; Graphite's frames and FPFH's normals face it.

``evaluate`` is the Python entry point (used by the training experiments to score weights files).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from graphite_features.errors import InvalidArgumentError
from graphite_features.extractor import GraphiteExtractor

from .descriptors import DescriptorCache, FpfhMethod, GraphiteMethod
from .pair_protocol import RansacSettings, Thresholds
from .realscan import Pair, draw_keypoints, machine_line, run_benchmark, summary_table, sweep_table, write_outputs

#: Folder of the redkitchen fragments inside the data folder.
SCENE = Path("scans") / "3dmatch_redkitchen"
#: Pair lists, in the order they are reported; the first chooses FPFH's radius.
PAIR_LISTS = ("3DMatch", "3DLoMatch")
#: Seed of the keypoint draw (combined with the fragment number).
KEYPOINT_SEED = 0
NUM_KEYPOINTS = 5000
VOXEL = 0.025
#: FPFH radii swept (metres). max_nn 500: a flat 0.3 m disc at 2.5 cm holds about 450 points, so the radius, not
#: the cap, bounds the search (at the tutorial's 100 every radius above about 0.14 m gives the same FPFH).
#: Normals within 2 voxels, 30 neighbours at most (as the SDK's register).
FPFH_RADII = (0.10, 0.15, 0.20, 0.25, 0.30)
FPFH_MAX_NN = 500
#: Fragments of ``--quick``: 5 3DMatch pairs and 1 3DLoMatch pair among them.
QUICK_FRAGMENTS = (0, 1, 2, 5)
METHODS = ("graphite", "fpfh")
#: Seed of the pair subset drawn by ``max_pairs``.
PAIR_SEED = 0


def read_gt_log(path: str | Path) -> list[tuple[int, int, np.ndarray]]:
    """Parse a 3DMatch ``gt.log``: records ``(i, j, T)`` where T (4, 4) maps fragment j into fragment i.

    Raises:
        InvalidArgumentError: a missing file or a malformed record.
    """
    path = Path(path)
    if not path.is_file():
        raise InvalidArgumentError(f"pair list {str(path)!r} does not exist")
    lines = [ln.split() for ln in path.read_text().splitlines() if ln.strip()]
    if len(lines) % 5:
        raise InvalidArgumentError(f"{path}: {len(lines)} non-empty lines; gt.log records take 5 lines each")
    records = []
    for k in range(0, len(lines), 5):
        head = lines[k]
        try:
            T = np.array([[float(v) for v in row] for row in lines[k + 1:k + 5]])
            i, j = int(head[0]), int(head[1])
        except (ValueError, IndexError) as exc:
            raise InvalidArgumentError(f"{path}: malformed record at line {k + 1}: {exc}") from exc
        if T.shape != (4, 4) or len(head) < 2:
            raise InvalidArgumentError(f"{path}: record at line {k + 1} is not 'i j n' and a 4x4 matrix")
        records.append((i, j, T))
    return records


def read_overlaps(path: str | Path) -> dict[tuple[int, int], float]:
    """``gt_overlap.log`` lines ``i,j,overlap`` as {(i, j): overlap}; {} when the file is absent."""
    path = Path(path)
    if not path.is_file():
        return {}
    out = {}
    for ln in path.read_text().splitlines():
        parts = ln.replace(",", " ").split()
        if len(parts) >= 3:
            out[int(parts[0]), int(parts[1])] = float(parts[2])
    return out


def load_pairs(scene: Path, list_name: str, fragments: Sequence[int] | None = None, max_pairs: int | None = None) -> list[Pair]:
    """Pairs of ``scene/list_name/gt.log`` (source = fragment j, target = fragment i), optionally
    only those whose two fragments are in ``fragments``, and at most ``max_pairs`` of them (a
    random subset drawn with ``default_rng(PAIR_SEED)``, kept in file order)."""
    overlaps = read_overlaps(scene / list_name / "gt_overlap.log")
    keep = None if fragments is None else set(fragments)
    pairs = [Pair(f"{i}_{j}", f"cloud_bin_{j}", f"cloud_bin_{i}", T, overlaps.get((i, j)))
             for i, j, T in read_gt_log(scene / list_name / "gt.log") if keep is None or {i, j} <= keep]
    if max_pairs is not None and len(pairs) > max_pairs:
        chosen = np.sort(np.random.default_rng(PAIR_SEED).choice(len(pairs), max_pairs, replace=False))
        pairs = [pairs[k] for k in chosen]
    return pairs


def evaluate(weights: str | os.PathLike | None = None, data: str | os.PathLike = "../shared/data", out: str | os.PathLike | None = None,
             methods: Sequence[str] = METHODS, quick: bool = False, *, patch_radius: float | None = None,
             fpfh_radii: Sequence[float] = FPFH_RADII, fpfh_max_nn: int = FPFH_MAX_NN,
             num_keypoints: int = NUM_KEYPOINTS, keypoint_seed: int = KEYPOINT_SEED,
             max_pairs: int | None = None, viewpoint: bool = False, register: bool = True,
             cache: str | os.PathLike | None = "default", workers: int = 2, progress: bool = True,
             log: Callable[[str], None] = print) -> dict:
    """Score Graphite (a weights file) and the FPFH radius sweep on redkitchen 3DMatch and 3DLoMatch.

    Args:
        weights: a weights file, or None for the bundled weights.
        data: the shared data folder (holding ``scans/3dmatch_redkitchen``).
        out: folder for ``3dmatch_pairs.csv``, ``3dmatch.json`` and ``3dmatch.md``; None writes nothing.
        methods: any of "graphite", "fpfh".
        quick: fragments 0, 1, 2 and 5 only (5 + 1 pairs), for CI.
        patch_radius: Graphite patch radius in metres (None: the extractor's default, 0.25 m).
        fpfh_radii: FPFH radii in metres; the highest 3DMatch FMR is reported as "fpfh".
        fpfh_max_nn: FPFH neighbour cap (500: the radius bounds the search).
        num_keypoints, keypoint_seed: the keypoint draw (5000, seed 0 by default).
        max_pairs: score at most this many pairs per list (a seeded random subset; None: all).
        viewpoint: give both methods the sensor position (the origin of each fragment's frame).
        register: run RANSAC for registration recall (False: FMR and inlier ratios only).
        cache: descriptor cache folder; "default" is ``<out>/cache`` (or no cache without ``out``), None disables it.
        workers: processes for RANSAC.
        progress: tqdm bars on stderr; log: where progress lines go.

    Returns:
        dict with ``summary`` ({"3DMatch": {"graphite": {...}, "fpfh": {...}}, "3DLoMatch": ...}, each
        with ``fmr``, ``fmr_mutual``, ``inlier_ratio``, ``inlier_ratio_mutual``, ``rr``, ``median_rre``,
        ``median_rte``, ``pairs``), ``sweep`` (FPFH per radius), ``fpfh_best_radius``, ``records`` (per
        pair), ``describe_seconds``, ``seconds`` (per stage), ``machine`` and ``settings``.

    Raises:
        InvalidArgumentError: unknown methods, missing data, bad counts.
    """
    t0 = time.perf_counter()
    unknown = set(methods) - set(METHODS)
    if unknown or not methods:
        raise InvalidArgumentError(f"methods must be a non-empty subset of {METHODS}, got {list(methods)}")
    if num_keypoints < 3 or workers < 1:
        raise InvalidArgumentError(f"num_keypoints must be >= 3 and workers >= 1, got {num_keypoints} and {workers}")
    scene = Path(data) / SCENE
    if not scene.is_dir():
        raise InvalidArgumentError(f"{str(scene)!r} is not a folder: pass the shared data folder as data")
    fragments = QUICK_FRAGMENTS if quick else None
    if max_pairs is not None and max_pairs < 1:
        raise InvalidArgumentError(f"max_pairs must be >= 1, got {max_pairs}")
    pair_lists = {name: load_pairs(scene, name, fragments, max_pairs) for name in PAIR_LISTS}
    ids = sorted({c for pairs in pair_lists.values() for p in pairs for c in (p.source, p.target)})
    clouds = {c: np.load(scene / f"{c}.npy").astype(np.float64) for c in ids}
    keypoints = {c: draw_keypoints(len(clouds[c]), num_keypoints, keypoint_seed, int(c.rsplit("_", 1)[1])) for c in ids}

    chosen = []
    extractor = None
    sensor = (0.0, 0.0, 0.0) if viewpoint else None
    if "graphite" in methods:
        options = {} if patch_radius is None else {"patch_radius": patch_radius}
        extractor = GraphiteExtractor(weights=weights, viewpoint=sensor, **options)
        chosen.append(GraphiteMethod(extractor))
    if "fpfh" in methods:
        chosen += [FpfhMethod(radius=float(r), normal_radius=2 * VOXEL, max_nn=fpfh_max_nn, viewpoint=sensor) for r in fpfh_radii]
    cache_dir = (None if out is None else Path(out) / "cache") if cache == "default" else cache
    th, ransac = Thresholds(), RansacSettings()
    log(f"3DMatch redkitchen: {len(ids)} fragments, {', '.join(f'{n} {len(p)} pairs' for n, p in pair_lists.items())}, "
        f"{num_keypoints} keypoints (seed {keypoint_seed}); {machine_line()}")
    result = run_benchmark(clouds, keypoints, pair_lists, chosen, th, ransac, cache=DescriptorCache(cache_dir),
                           workers=workers, register=register, show_progress=progress, log=log)
    settings = {"data": str(scene), "quick": quick, "max_pairs": max_pairs, "fragments": len(ids), "num_keypoints": num_keypoints,
                "keypoint_seed": keypoint_seed,
                "weights": "bundled" if weights is None else str(weights), "patch_radius": None if extractor is None else extractor.patch_radius,
                "viewpoint": sensor, "register": register,
                "fpfh_radii": list(fpfh_radii), "fpfh_max_nn": fpfh_max_nn, "normal_radius": 2 * VOXEL, "thresholds": th, "ransac": ransac}
    result.update(settings=settings, machine=machine_line(), wall_s=time.perf_counter() - t0)
    if out is not None:
        write_outputs(Path(out), "3dmatch", result, markdown(result), settings)
    return result


def markdown(result: dict) -> str:
    """The summary and sweep tables with the settings that produced them."""
    s = result["settings"]
    th, rs = s["thresholds"], s["ransac"]
    radius = "—" if s["patch_radius"] is None else f"{s['patch_radius']:g} m"
    subset = f", at most {s['max_pairs']} random pairs per list (seed {PAIR_SEED})" if s.get("max_pairs") else ""
    text = (f"Redkitchen test fragments at 2.5 cm ({s['fragments']} fragments{', quick subset' if s['quick'] else ''}{subset}), "
            f"{s['num_keypoints']} random keypoints per fragment (seed {s['keypoint_seed']}), Graphite weights: {s['weights']} "
            f"(patch radius {radius}); sensor position {'given (origin)' if s.get('viewpoint') else 'not given'}; "
            f"FPFH max_nn {s['fpfh_max_nn']}, normals radius {s['normal_radius']:g} m / 30 neighbours, "
            f"radius chosen by 3DMatch FMR. Inlier: tau1 = {th.tau1:g} m; FMR: inlier ratio >= tau2 = {th.tau2:g}; "
            f"RR: Open3D correspondence RANSAC on the plain matches (distance {th.ransac_distance:g} m, ransac_n {rs.ransac_n}, "
            f"edge length {rs.edge_length:g}, {rs.max_iteration} iterations, confidence {rs.confidence:g}, seed {rs.seed}), "
            f"success when RRE < {th.rre_deg:g} deg and RTE < {th.rte:g} m. Median RRE/RTE over the successful pairs. "
            f"Wall time {result['wall_s']:.0f} s ({result['machine']}).\n\n")
    return text + summary_table(result) + "\n\nFPFH radius sweep (no RANSAC):\n\n" + sweep_table(result) + "\n"
