"""``reconstruct``: many scans into one frame. Describe once, choose pairs, register, verify, solve.

Stages (each with its progress bar, each result on disk as it comes):

1. read every scan once for its scale (a scan that cannot be read is named and left out; scans
   whose point spacings differ tenfold are refused as a unit mistake);
2. describe every scan once with ``register``'s stages (``prepare_cloud``, ``pick_seeds``,
   ``describe_cloud``), one ``.npz`` each in ``OUT_DIR/cache/scans``;
3. choose candidate pairs from global signatures and the input order (:mod:`.signatures`);
4. register them on the cached descriptors (``register_described``), on the process pool or Dask;
5. verify each result (:mod:`.verify`: support, overlap, free space, cycle consistency);
6. solve the pose graph of each component with Open3D (:mod:`.graph`), the first scan of each
   component fixed as its frame; when several components are left, try the most similar pairs
   between them and go back to 5;
7. refine every kept edge by ICP from the solved poses (multiway ICP) where it fits better, and solve again.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import shutil
import sys
import tempfile
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..batch import _dask_client
from ..config import RegistrationConfig
from ..errors import GraphiteError, GraphiteWarning, InvalidArgumentError, check_positive, check_positive_int, check_viewpoint
from ..extractor import GraphiteExtractor
from ..io.conversion import as_point_set
from ..registration import UNIT_MISMATCH_FACTOR, check_features, default_extractor
from . import tasks
from .config import ReconstructionConfig
from .graph import GraphEdge, Solution, components, solve
from .signatures import Candidate, candidate_pairs, fit_codebook, joining_pairs, sample_rows, signatures
from .store import Store, describe_key, file_identity, pair_key, scan_key
from .verify import Shape, cycle_filter, weak_joint
from .workers import Workers

#: Fewest scans a reconstruction needs that could be read and described.
MIN_SCANS = 2


@dataclass
class PairResult:
    """One registered pair: scans ``source`` -> ``target`` (input positions), why it was tried, what came of it.

    Attributes:
        reasons: "sequence", "similar", "joining" (:class:`~graphite_features.multiway.signatures.Candidate`).
        similarity: the cosine of the two scans' signatures.
        record: the measures of :func:`~graphite_features.multiway.tasks.register_pair` (None if the pair failed).
        verdict: "kept" (an edge of the solved graph) or why it was left out.
        seconds: the registration's time on its worker (0 when read from the cache).
    """

    source: int
    target: int
    reasons: list[str]
    similarity: float
    record: dict | None
    verdict: str = ""
    seconds: float = 0.0

    @property
    def transformation(self) -> np.ndarray | None:
        """(4, 4) the pairwise pose mapping ``source`` into ``target`` (None if the pair failed)."""
        if self.record is None or "transformation" not in self.record:
            return None
        return np.asarray(self.record["transformation"])


@dataclass
class Reconstruction:
    """What :func:`~graphite_features.reconstruct` found.

    Attributes:
        scans: each input's path (None for a cloud given in memory), in input order.
        poses: per scan, the (4, 4) pose mapping it into its component's frame (the frame of the
            component's first scan), or None for a scan that could not be read or described.
        components: per scan, its component (0 the largest; a scan that joined nothing is a
            component of its own), or None for a scan left out.
        errors: scan position -> why it was left out.
        pairs: every pair registered, with its reasons, measures and verdict.
        voxel_size: the voxel used (given or estimated), in the scans' units.
        seconds: wall time per stage ("reading", "describing", "pairing", "registering", "solving",
            "refining", "total"); described / registered: how many scans and pairs were computed
            in this call (the rest came from the cache).
        scan_seconds / pair_seconds: worker seconds of each scan described and each pair registered in this call.
        out_dir: the output folder (None when the call kept nothing on disk).
    """

    scans: list[str | None]
    poses: list[np.ndarray | None]
    components: list[int | None]
    errors: dict[int, str]
    pairs: list[PairResult]
    voxel_size: float
    seconds: dict[str, float] = field(default_factory=dict)
    described: int = 0
    registered: int = 0
    scan_seconds: list[float] = field(default_factory=list)
    pair_seconds: list[float] = field(default_factory=list)
    out_dir: Path | None = None

    @property
    def component_count(self) -> int:
        return len({c for c in self.components if c is not None})

    @property
    def component_sizes(self) -> list[int]:
        """Scans in each component, largest first (component 0)."""
        return [sum(c == k for c in self.components) for k in range(self.component_count)]

    @property
    def connected(self) -> bool:
        """Every scan was read, described and placed in one component."""
        return not self.errors and self.component_count == 1

    @property
    def largest_share(self) -> float:
        """Share of all the scans (those left out included) in the largest component."""
        return sum(c == 0 for c in self.components) / len(self.components)

    def relative_pose(self, source: int, target: int) -> np.ndarray | None:
        """(4, 4) pose mapping scan ``source`` into scan ``target``'s frame from the solved poses, or
        None when they are not in one component."""
        cs, ct = self.components[source], self.components[target]
        if cs is None or cs != ct:
            return None
        return np.linalg.inv(self.poses[target]) @ self.poses[source]

    def summary(self) -> str:
        """A few lines: scans placed, components, pairs tried and kept, time."""
        sizes = self.component_sizes
        kept = sum(p.verdict == "kept" for p in self.pairs)
        reasons = {r: sum(r in p.reasons for p in self.pairs) for r in ("sequence", "similar", "joining")}
        why = ", ".join(f"{n} {r}" for r, n in reasons.items() if n)
        lines = [f"{len(self.scans)} scans, voxel {self.voxel_size:g}: {sizes[0] if sizes else 0} in the largest component "
                 f"({100 * self.largest_share:.0f} %), {self.component_count} component(s)"
                 + (f", {len(self.errors)} left out" if self.errors else ""),
                 f"{len(self.pairs)} pairs tried ({why}; {self.registered} registered now, the rest from the cache), {kept} kept as edges",
                 f"time {self.seconds.get('total', 0):.1f} s (" + ", ".join(f"{k} {v:.1f}" for k, v in self.seconds.items()
                                                                         if k != "total") + ")"]
        if len(sizes) > 1:
            lines.append("components: " + ", ".join(f"{k}: {n} scan(s)" for k, n in enumerate(sizes)))
        return "\n".join(lines)


# --------------------------------------------------------------------------- inputs

def _viewpoints(viewpoint, count: int) -> list[np.ndarray | None]:
    """Per scan sensor position given by the caller: None, one (3,) for all, or one (3,) or None per scan."""
    if viewpoint is None:
        return [None] * count
    try:
        one = check_viewpoint(viewpoint)
        return [one] * count
    except InvalidArgumentError:
        pass
    if not isinstance(viewpoint, Sequence) or isinstance(viewpoint, str) or len(viewpoint) != count:
        raise InvalidArgumentError(f"viewpoint must be None, (x, y, z) for every scan, or one (x, y, z) or None per scan "
                                   f"({count}), got {viewpoint!r}")
    return [None if v is None else check_viewpoint(v, f"viewpoint[{k}]") for k, v in enumerate(viewpoint)]


def _describer(features, voxel: float, config: RegistrationConfig) -> GraphiteExtractor | str:
    """``features`` as the workers describe with: "fpfh", or an extractor on one thread."""
    if isinstance(features, GraphiteExtractor):
        return features.replace(num_threads=1)
    if features == "fpfh":
        return "fpfh"
    return default_extractor(voxel, None if features == "graphite" else features, config=config, num_threads=1)


def _label(k: int, path: str | None) -> str:
    return path if path is not None else f"clouds[{k}]"


def _choose_voxel(voxel_size, stats: dict[int, dict], labels: list[str]) -> float:
    """The voxel (given, or the median of the scans' estimates), after the unit checks."""
    spacing = {k: s["spacing"] for k, s in stats.items()}
    median = float(np.median(list(spacing.values())))
    odd = [k for k, s in spacing.items() if s > UNIT_MISMATCH_FACTOR * median or s * UNIT_MISMATCH_FACTOR < median]
    if odd:
        names = ", ".join(f"{labels[k]} ({spacing[k]:.3g})" for k in odd[:5]) + (" ..." if len(odd) > 5 else "")
        raise InvalidArgumentError(f"scans of different units? the point spacing of {len(odd)} scan(s) is over {UNIT_MISMATCH_FACTOR:g}x "
                                   f"away from the median {median:.3g} of all: {names}; convert them to one unit")
    if voxel_size is None:
        voxel = float(np.median([s["voxel_estimate"] for s in stats.values()]))
        if not voxel > 0:
            raise InvalidArgumentError("cannot estimate voxel_size from the scans (their points coincide); pass voxel_size")
        return voxel
    voxel = check_positive("voxel_size", voxel_size)
    small = [k for k, s in spacing.items() if voxel * UNIT_MISMATCH_FACTOR < s]
    if small:
        raise InvalidArgumentError(f"voxel_size={voxel:g} is over {UNIT_MISMATCH_FACTOR:g}x smaller than the point spacing of "
                                   f"{labels[small[0]]} ({spacing[small[0]]:.3g}): are the scans in other units? Leave voxel_size "
                                   f"out to estimate it (the scans suggest {np.median([s['voxel_estimate'] for s in stats.values()]):.3g})")
    big = [k for k, s in stats.items() if voxel > UNIT_MISMATCH_FACTOR * s["voxel_estimate"]]
    if big:
        warnings.warn(f"voxel_size={voxel:g} is over {UNIT_MISMATCH_FACTOR:g}x the estimated voxel size of {len(big)} scan(s) "
                      f"(e.g. {labels[big[0]]}: {stats[big[0]]['voxel_estimate']:.3g}): are the scans in the units of voxel_size?",
                      GraphiteWarning, stacklevel=3)
    return voxel


# --------------------------------------------------------------------------- verification

def _local_check(m: dict, cfg: ReconstructionConfig) -> str | None:
    """Why a pose fails its own checks (support, overlap, free space), or None."""
    if m["support"] < cfg.min_support:
        return f"support {m['support']} < {cfg.min_support} matches"
    if (overlap := min(m["fitness"], m["fitness_target"])) < cfg.min_overlap:
        return f"overlap {overlap:.3f} < {cfg.min_overlap:g}"
    if m["free_space"] is not None and m["free_space"] > cfg.max_free_space:
        return f"puts {100 * m['free_space']:.0f} % of a scan in the other's free space"
    return None


def _verify(pairs: dict[tuple[int, int], PairResult], shapes: dict[int, Shape], voxel: float,
            cfg: ReconstructionConfig) -> list[GraphEdge]:
    """Set every pair's verdict from its pose's own checks, the cycle filter and the joints; the edges that pass.

    After the cycle filter, a pose that closes no triangle stays only as a clear winner (its
    runner-up at most ``lone_ambiguity`` of its support).
    """
    local: dict[tuple[int, int], dict] = {}
    for key, p in pairs.items():
        r = p.record
        if r is None or "transformation" not in r:
            p.verdict = "registration failed" + (f": {r['error']}" if r and "error" in r else "")
            continue
        fail = _local_check(r, cfg) if "fitness" in r else f"support {r['support']} < {cfg.min_support} matches"
        if fail is None:
            local[key] = r
        else:
            p.verdict = fail
    verdict = cycle_filter({k: np.asarray(r["transformation"]) for k, r in local.items()}, shapes, cfg.loop_voxels * voxel,
                           {k: r["support"] for k, r in local.items()})
    kept: dict[tuple[int, int], int] = {}
    for key, r in local.items():
        p = pairs[key]
        if key in verdict.removed:
            p.verdict = "cycle check: " + verdict.removed[key]
        elif verdict.kept[key] == 0 and r["runner_up"] > cfg.lone_ambiguity * r["support"]:
            p.verdict = f"closes no triangle, and another pose has {r['runner_up']} of its {r['support']} matches"
        else:
            kept[key] = r["support"]
    edges = []
    for key, w in kept.items():
        p = pairs[key]
        p.verdict = "kept"
        edges.append(GraphEdge(key[0], key[1], np.asarray(p.record["transformation"]), np.asarray(p.record["information"]), w))
    return edges


def _cut_weak_joints(nodes: list[int], edges: list[GraphEdge], pairs: dict[tuple[int, int], PairResult],
                     cfg: ReconstructionConfig) -> list[GraphEdge]:
    """The edges left once every group of scans hung on one scan's registrations is cut loose
    (:func:`~graphite_features.multiway.verify.weak_joint`); the cut pairs' verdicts say why."""
    kept = {(e.source, e.target): e for e in edges}
    clear = {k for k in kept if pairs[k].record["runner_up"] <= cfg.lone_ambiguity * pairs[k].record["support"]}
    while True:
        comp = components(nodes, list(kept))
        split = None
        for c in sorted(set(comp.values())):
            members = [n for n in nodes if comp[n] == c]
            split = weak_joint(members, {k: e.support for k, e in kept.items() if comp[k[0]] == c}, cfg.bridge_support, clear)
            if split is not None:
                break
        if split is None:
            return list(kept.values())
        left, right = split
        cut = [k for k in kept if (k[0] in left and k[1] in right) or (k[0] in right and k[1] in left)]
        total = sum(kept[k].support for k in cut)
        for k in cut:
            pairs[k].verdict = (f"weak joint: one of {len(cut)} pair(s) joining groups of {len(left)} and {len(right)} scans, all "
                                f"through one scan on a side, none a clear winner, {total} matches in all (< {cfg.bridge_support})")
            del kept[k]


# --------------------------------------------------------------------------- the call

def reconstruct(clouds, voxel_size: float | None = None, *, viewpoint=None, features="graphite", out_dir: str | os.PathLike | None = None,
                config: ReconstructionConfig | None = None, registration: RegistrationConfig | None = None,
                workers: int | None = None, client=None, seed: int = 0, write_map: bool = False,
                progress: bool = True) -> Reconstruction:
    """Put many scans in one frame: describe each once, register chosen pairs, verify, solve a pose graph.

    Args:
        clouds: the scans, at least two: file paths (any format :func:`~graphite_features.read_point_cloud`
            reads) or clouds in memory (arrays, Open3D clouds, PointSets), in their order of capture when
            they have one (neighbours in this order are paired, see ``config.sequence_neighbours``).
        voxel_size: the voxel in the scans' units (None: the median of the scans' estimates,
            :func:`~graphite_features.registration.estimate_voxel_size`); every distance follows it.
        viewpoint: each scan's sensor position in its own frame: (x, y, z) for all (``(0, 0, 0)`` for
            scans in their sensor's frame), a list with one (x, y, z) or None per scan, or None (each
            file's own, e.g. a PCD's ``VIEWPOINT``). Graphite's patch frames and the free-space check use it.
        features: as :func:`~graphite_features.register`'s: "graphite" (the default model), a bundled
            model's name ("graphite-outdoor" for outdoor laser scans), a weights file, a
            :class:`~graphite_features.GraphiteExtractor`, or "fpfh".
        out_dir: folder for ``poses.json``, ``report.json``, the map and the cache of described
            scans and registered pairs (a rerun with the same scans and settings reads them instead of
            computing them again). None: a temporary folder, removed before returning.
        config: which pairs are tried and trusted (:class:`~graphite_features.multiway.ReconstructionConfig`).
        registration: ``register``'s factors (:class:`~graphite_features.RegistrationConfig`).
        workers: local worker processes (default: one per CPU core; 1 runs everything in this process).
        client: a ``dask.distributed.Client`` or a scheduler address: run the scans and pairs on a Dask
            cluster (its workers must read the scan files and ``out_dir`` at the same paths).
        seed: seeds the patches, RANSAC and the codebook; results repeat for a seed.
        write_map: also write ``map.ply`` (the largest component fused, voxel-downsampled, coloured by
            scan) and ``map.png`` (its top view) into ``out_dir`` (needs matplotlib).
        progress: progress bars on stderr (when it is a terminal).

    Returns:
        :class:`Reconstruction`; ``connected`` says whether every scan joined one component. A scan
        that fails to load or describe is named in a GraphiteWarning and left out (pose None); when
        no pair can be verified, every scan is a component of its own and a GraphiteWarning says so.

    Raises:
        InvalidArgumentError: fewer than two scans that can be read and described, scans whose point
            spacings differ over tenfold (mixed units), bad options.
    """
    t_start = time.perf_counter()
    if isinstance(clouds, (str, os.PathLike)) or not isinstance(clouds, Sequence):
        raise InvalidArgumentError(f"clouds must be a list of scans (paths or clouds), got {type(clouds).__name__}")
    if len(clouds) < MIN_SCANS:
        raise InvalidArgumentError(f"reconstruct needs at least {MIN_SCANS} scans, got {len(clouds)}")
    check_features(features)
    cfg = config or ReconstructionConfig()
    reg_cfg = registration or RegistrationConfig()
    if not isinstance(cfg, ReconstructionConfig) or not isinstance(reg_cfg, RegistrationConfig):
        raise InvalidArgumentError("config must be a ReconstructionConfig and registration a RegistrationConfig")
    workers = None if workers is None else check_positive_int("workers", workers)
    sensors = _viewpoints(viewpoint, len(clouds))
    seed = int(seed)
    if write_map:
        from ..viz import _matplotlib

        _matplotlib()  # fail before the work when matplotlib is missing
    temporary = out_dir is None
    root = Path(tempfile.mkdtemp(prefix="graphite-reconstruct-")) if temporary else Path(out_dir)
    if root.exists() and not root.is_dir():
        raise InvalidArgumentError(f"output folder {str(root)!r} is a file")
    dask, close = _dask_client(client)
    try:
        with Workers(workers, dask) as pool:
            return _reconstruct(clouds, voxel_size, sensors, features, root, cfg, reg_cfg, pool, seed, write_map, progress, t_start,
                                temporary)
    finally:
        if close:
            dask.close()
        if temporary:
            shutil.rmtree(root, ignore_errors=True)


def _reconstruct(clouds, voxel_size, sensors, features, root: Path, cfg: ReconstructionConfig, reg_cfg: RegistrationConfig,
                 pool: Workers, seed: int, write_map: bool, progress: bool, t_start: float, temporary: bool) -> Reconstruction:
    store = Store(root)
    n = len(clouds)
    seconds: dict[str, float] = {}
    errors: dict[int, str] = {}
    paths: list[str | None] = []
    files: list[str | None] = []  # what the workers read
    identities: dict[int, dict] = {}
    for k, c in enumerate(clouds):
        if isinstance(c, (str, os.PathLike)):
            paths.append(str(c))
            try:
                identities[k] = file_identity(c)
                files.append(str(c))
            except OSError:
                errors[k] = f"point cloud file {str(c)!r} does not exist"
                files.append(None)
            continue
        paths.append(None)
        try:
            ps = as_point_set(c, name=f"clouds[{k}]", min_points=1)
        except GraphiteError as exc:
            errors[k] = str(exc)
            files.append(None)
            continue
        digest = hashlib.sha256(ps.points.tobytes() + (b"" if ps.normals is None else ps.normals.tobytes())
                                + (b"" if ps.viewpoint is None else np.asarray(ps.viewpoint).tobytes())).hexdigest()[:24]
        f = store.inputs_dir / f"{digest}{tasks.INPUT_SUFFIX}"
        if not f.is_file():
            tasks.save_input_cloud(ps, f)
        identities[k] = {"content": digest}
        files.append(str(f))
    labels = [_label(k, p) for k, p in enumerate(paths)]

    def leave_out(k: int, error: str) -> None:
        errors[k] = error
        warnings.warn(f"{labels[k]}: {error} (left out)", GraphiteWarning, stacklevel=4)

    for k, e in sorted(errors.items()):
        warnings.warn(f"{labels[k]}: {e} (left out)", GraphiteWarning, stacklevel=3)

    # 1. read each scan once for its scale
    t0 = time.perf_counter()
    inspected_file = store.root / "cache" / "inspected.json"
    inspected = json.loads(inspected_file.read_text()) if inspected_file.is_file() else {}
    ident_key = {k: hashlib.sha256(json.dumps(identities[k], sort_keys=True).encode()).hexdigest()[:24] for k in identities}
    todo = [k for k in range(n) if k not in errors and ident_key[k] not in inspected]

    def inspected_one(idx: int, value) -> None:
        stats, error, _, _ = value
        k = todo[idx]
        if error is None:
            inspected[ident_key[k]] = stats
        else:
            leave_out(k, error)

    # reading is light: here, while the pool starts on the first heavy stage
    Workers(1).run([(files[k],) for k in todo], tasks.inspect_scan, (), "reading", progress, inspected_one)
    inspected_file.write_text(json.dumps(inspected))
    stats = {k: inspected[ident_key[k]] for k in range(n) if k not in errors}
    seconds["reading"] = time.perf_counter() - t0
    _need_scans(stats, errors, labels)
    voxel = _choose_voxel(voxel_size, stats, labels)

    # 2. describe each scan once
    t0 = time.perf_counter()
    describer = _describer(features, voxel, reg_cfg)
    dsettings = tasks.DescribeSettings(voxel, describer, reg_cfg, seed)
    keys = {k: scan_key(identities[k], describe_key(dsettings, sensors[k])) for k in stats}
    todo = [k for k in stats if not store.has_scan(keys[k])]
    scan_seconds: list[float] = []

    def described_one(idx: int, value) -> None:
        arrays, error, sec, notes = value
        k = todo[idx]
        for note in notes:
            warnings.warn(f"{labels[k]}: {note}", GraphiteWarning, stacklevel=4)
        if error is None:
            store.save_scan(keys[k], arrays)
            scan_seconds.append(sec)
        else:
            leave_out(k, error)

    pool.run([(files[k], sensors[k]) for k in todo], tasks.describe_scan, (dsettings,), "describing", progress, described_one)
    scans = [k for k in range(n) if k not in errors]
    _need_scans({k: None for k in scans}, errors, labels)
    scan_files = {k: str(store.scan_file(keys[k])) for k in scans}
    seconds["describing"] = time.perf_counter() - t0

    # 3. signatures and candidate pairs
    t0 = time.perf_counter()
    shapes, similarity = _signatures(scans, scan_files, cfg, seed, n, progress)
    candidates = candidate_pairs(similarity, cfg.top_k, cfg.sequence_neighbours, order=scans)
    seconds["pairing"] = time.perf_counter() - t0

    screen = tasks.PairSettings(voxel, reg_cfg, seed, "screen", cfg.min_support, cfg.support_voxels, cfg.information_voxels)
    full = dataclasses.replace(screen, mode="full")
    pairs: dict[tuple[int, int], PairResult] = {}
    pair_seconds: list[float] = []
    seconds["registering"] = seconds["solving"] = 0.0

    def register(batch: list[Candidate], settings: tasks.PairSettings) -> None:
        t = time.perf_counter()
        fresh = []
        for c in batch:
            key = pair_key(keys[c.i], keys[c.j], settings)
            cached = store.pairs.get(key)
            if (c.i, c.j) in pairs:  # tried before in screening: now in full
                pairs[c.i, c.j].reasons += [r for r in c.reasons if r not in pairs[c.i, c.j].reasons]
                if cached is not None:
                    pairs[c.i, c.j].record = cached
            else:
                pairs[c.i, c.j] = PairResult(c.i, c.j, list(c.reasons), c.similarity, cached)
            if cached is None:
                fresh.append((c, key))
        fresh.sort(key=lambda ck: (ck[0].i, ck[0].j))  # neighbouring jobs share scans (each worker keeps a few loaded)

        def registered_one(idx: int, value) -> None:
            record, error, sec, _ = value
            c, key = fresh[idx]
            record = {"error": error} if error is not None else record
            store.add_pair(key, record)
            pairs[c.i, c.j].record, pairs[c.i, c.j].seconds = record, sec
            if error is None:
                pair_seconds.append(sec)

        pool.run([(scan_files[c.i], scan_files[c.j]) for c, _ in fresh], tasks.register_pair, (settings,), "registering", progress,
                 registered_one)
        seconds["registering"] += time.perf_counter() - t

    def verify_and_solve() -> Solution:
        t = time.perf_counter()
        edges = _verify(pairs, shapes, voxel, cfg)
        with _bar(len(scans), "solving", progress) as bar:
            while True:  # the solve may drop edges, which may leave a weak joint: cut it and solve again
                edges = _cut_weak_joints(scans, edges, pairs, cfg)
                bar.reset()
                sol = _solve(scans, edges, shapes, voxel, cfg, progress=lambda k: bar.update(min(k, bar.total - bar.n)))
                for e in edges:
                    if (e.source, e.target) in sol.dropped:
                        pairs[e.source, e.target].verdict = "pose graph: " + sol.dropped[e.source, e.target]
                if len(sol.edges) == len(edges):
                    break
                edges = sol.edges
        seconds["solving"] += time.perf_counter() - t
        return sol

    register(candidates, screen)
    solution = verify_and_solve()
    for _ in range(cfg.join_rounds):
        if len(set(solution.component.values())) < 2:
            break
        done = {k for k, p in pairs.items() if p.record is None or p.record.get("full", True)}
        extra = joining_pairs(similarity, solution.component, done, cfg.join_pairs)
        if not extra:
            break
        register(extra, full)  # the consensus stage too: the pairs that join parts are often the weak ones
        solution = verify_and_solve()

    # 7. multiway ICP from the solved poses
    t0 = time.perf_counter()
    if cfg.refine and solution.edges:
        solution = _refine(solution, pairs, scan_files, shapes, voxel, cfg, full, pool, progress)
    seconds["refining"] = time.perf_counter() - t0

    poses = [solution.poses.get(k) if k not in errors else None for k in range(n)]
    comps = [solution.component.get(k) if k not in errors else None for k in range(n)]
    result = Reconstruction(paths, poses, comps, errors, [pairs[k] for k in sorted(pairs)], voxel, seconds,
                            described=len(scan_seconds), registered=len(pair_seconds), scan_seconds=scan_seconds,
                            pair_seconds=pair_seconds, out_dir=None if temporary else root)
    if not any(p.verdict == "kept" for p in result.pairs):
        warnings.warn(f"no pair of the {len(scans)} scans could be verified ({len(pairs)} tried): every scan is a component of its "
                      "own; check voxel_size, the sensor positions and that the scans overlap", GraphiteWarning, stacklevel=3)
    seconds["total"] = time.perf_counter() - t_start
    if not temporary:
        _write(store, result, labels, scan_files, shapes, write_map, seed)
    return result


def _need_scans(available: dict, errors: dict[int, str], labels: list[str]) -> None:
    if len(available) >= MIN_SCANS:
        return
    why = "; ".join(f"{labels[k]}: {e}" for k, e in sorted(errors.items())[:5])
    raise InvalidArgumentError(f"reconstruct needs at least {MIN_SCANS} scans that can be read and described, got "
                               f"{len(available)}" + (f" ({why})" if why else ""))


@contextlib.contextmanager
def _bar(total: int, desc: str, progress: bool):
    from tqdm.auto import tqdm

    with tqdm(total=total, desc=desc, unit="scan", file=sys.stderr, disable=None if progress else True, dynamic_ncols=True) as bar:
        yield bar


def _signatures(scans: list[int], scan_files: dict[int, str], cfg: ReconstructionConfig, seed: int, n: int,
                progress: bool) -> tuple[dict[int, Shape], np.ndarray]:
    """Each scan's shape and the (n, n) similarity of their signatures (two passes over the files, one scan held at a time)."""
    shapes: dict[int, Shape] = {}
    samples = []
    with _bar(2 * len(scans), "pairing", progress) as bar:
        for k in scans:
            with np.load(scan_files[k]) as z:
                shapes[k] = Shape(z["centroid"], z["covariance"])
                samples.append(sample_rows(z["descriptors"], cfg.signature_sample, seed + k))
            bar.update()
        codebook = fit_codebook(np.concatenate(samples), cfg.words, seed)
        del samples

        def descriptor_sets():
            for k in scans:
                with np.load(scan_files[k]) as z:
                    yield z["descriptors"]
                bar.update()

        sig = signatures(descriptor_sets(), codebook)
    similarity = np.full((n, n), -np.inf)
    similarity[np.ix_(scans, scans)] = sig @ sig.T
    return shapes, similarity


def _solve(nodes: list[int], edges: list[GraphEdge], shapes: dict[int, Shape], voxel: float, cfg: ReconstructionConfig,
           progress=None) -> Solution:
    """:func:`~graphite_features.multiway.graph.solve` with the pose-graph settings of ``cfg``."""
    return solve(nodes, edges, shapes, voxel, residual_voxels=cfg.residual_voxels, information_voxels=cfg.information_voxels,
                 edge_prune_threshold=cfg.edge_prune_threshold, preference_loop_closure=cfg.preference_loop_closure, progress=progress)


def _refine(solution: Solution, pairs, scan_files, shapes, voxel: float, cfg: ReconstructionConfig, psettings, pool: Workers,
            progress: bool) -> Solution:
    """Multiway ICP: each kept edge refined by ICP from the solved poses; kept where ICP fits at least as well; solved again."""
    jobs, edges = [], list(solution.edges)
    for e in edges:
        start = np.linalg.inv(solution.poses[e.target]) @ solution.poses[e.source]
        jobs.append((scan_files[e.source], scan_files[e.target], start))
    refined: dict[int, dict] = {}

    def refined_one(idx: int, value) -> None:
        record, error, _, _ = value
        if error is None:
            refined[idx] = record

    pool.run(jobs, tasks.refine_pair, (psettings,), "refining", progress, refined_one)
    better = []
    for k, e in enumerate(edges):
        r = refined.get(k)
        pair = pairs[e.source, e.target]
        if r is not None and r["fitness"] >= pair.record["fitness"]:
            better.append(GraphEdge(e.source, e.target, np.asarray(r["transformation"]), np.asarray(r["information"]), e.support))
        else:
            better.append(e)
    nodes = sorted(solution.poses)
    new = _solve(nodes, better, shapes, voxel, cfg)
    if len(set(new.component.values())) > len(set(solution.component.values())):
        return solution  # refining split a component: keep the unrefined solution
    return new


def _write(store: Store, result: Reconstruction, labels: list[str], scan_files: dict[int, str], shapes, write_map: bool,
           seed: int) -> None:
    from .output import poses_document

    store.write_json("poses.json", poses_document(result.scans, result.poses, result.components))
    store.write_json("report.json", report_document(result, labels))
    if write_map:
        import open3d as o3d

        from .output import fuse, map_picture, scan_colours

        members = [k for k, c in enumerate(result.components) if c == 0]
        colours = scan_colours(len(result.scans))[members]
        files = [scan_files[k] for k in members]
        poses = [result.poses[k] for k in members]
        o3d.io.write_point_cloud(str(store.root / "map.ply"), fuse(files, poses, colours, result.voxel_size))
        map_picture(files, poses, colours, store.root / "map.png",
                    f"largest component: {len(members)} of {len(result.scans)} scans, coloured by scan (input order)", seed=seed)


def report_document(result: Reconstruction, labels: list[str]) -> dict:
    """``report.json``: the scans, every pair tried with its reasons, measures and verdict, the components, the times."""
    degree = {k: 0 for k in range(len(result.scans))}
    for p in result.pairs:
        if p.verdict == "kept":
            degree[p.source] += 1
            degree[p.target] += 1
    pairs = []
    for p in result.pairs:
        r = dict(p.record or {})
        r.pop("information", None)
        pairs.append({"source": p.source, "target": p.target, "reasons": p.reasons, "similarity": round(p.similarity, 4),
                      "verdict": p.verdict, **r})
    return {"voxel_size": result.voxel_size, "connected": result.connected, "components": result.component_count,
            "largest_share": result.largest_share,
            "scans": [{"scan": labels[k], "component": result.components[k], "edges": degree[k], "error": result.errors.get(k)}
                      for k in range(len(result.scans))],
            "pairs_tried": len(result.pairs),
            "pairs_by_reason": {r: sum(r in p.reasons for p in result.pairs) for r in ("sequence", "similar", "joining")},
            "edges_kept": sum(p.verdict == "kept" for p in result.pairs), "pairs": pairs, "seconds": result.seconds,
            "described_now": result.described, "registered_now": result.registered,
            "median_scan_seconds": float(np.median(result.scan_seconds)) if result.scan_seconds else None,
            "median_pair_seconds": float(np.median(result.pair_seconds)) if result.pair_seconds else None}
