"""Describe or register many clouds: a process pool on this machine, or a Dask cluster.

:func:`describe_many` writes one ``.npz`` per input (the layout of ``graphite describe``);
:func:`register_many` writes one JSON line per pair. Both keep going past a failing input,
report it, and return one :class:`BatchItem` per input in input order.

Each local worker process runs torch and Open3D on one thread, so ``workers`` processes use
about ``workers`` cores; at most ``2 * workers`` inputs are in flight (read, described, not yet
written), which bounds memory. On Dask, the inputs must be paths the workers can read (a shared
filesystem); results come back to this process, which writes every output, and each task sets
torch and Open3D to one thread in its worker process (run one Dask thread per core).
"""

from __future__ import annotations

import itertools
import json
import os
import sys
import time
import warnings
from collections.abc import Callable, Iterable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import GraphiteWarning, InvalidArgumentError, check_positive, check_positive_int

#: Inputs in flight per worker: enough to keep workers busy, few enough to bound memory.
IN_FLIGHT_PER_WORKER = 2
#: Seconds to wait for a Dask scheduler given by address.
SCHEDULER_TIMEOUT_S = 10


@dataclass(frozen=True)
class BatchItem:
    """Outcome of one input of :func:`describe_many` or one pair of :func:`register_many`.

    Attributes:
        input: the input path (for pairs: ``"SOURCE -> TARGET"``).
        output: where its result went (the ``.npz``; for pairs the JSON-lines file), None if it failed.
        error: None on success, else a one-line description of what went wrong.
        seconds: wall time of the work on the worker.
        summary: small result numbers: ``patches`` and ``points`` for descriptions; ``fitness``,
            ``voxel_size`` and ``success`` for registrations.
    """

    input: str
    output: str | None
    error: str | None
    seconds: float
    summary: dict

    @property
    def ok(self) -> bool:
        return self.error is None


# --------------------------------------------------------------------------- work done on workers

def _single_thread() -> None:
    """One torch and one Open3D thread in this worker process (parallelism comes from the workers)."""
    import open3d as o3d
    import torch

    torch.set_num_threads(1)
    o3d.utility.set_max_threads(1)


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def read_cloud_to_describe(path: str, voxel_size: float | None = None):
    """Read a cloud file as a PointSet; with ``voxel_size``, prepared as ``register`` prepares it
    (:func:`~graphite_features.pipeline.prepare_cloud`: downsampled, normals averaged or estimated)."""
    from .errors import check_positive
    from .io.conversion import read_point_cloud
    from .pipeline import prepare_cloud

    cloud = read_point_cloud(path)
    return cloud if voxel_size is None else prepare_cloud(cloud, check_positive("voxel_size", voxel_size))


def describe_record(features, cloud, *, downsampled: bool) -> dict[str, np.ndarray]:
    """The arrays ``graphite describe`` saves: keypoints (S, 3), descriptors (S, 32), scores (S,),
    seeds (S,), keypoint_indices (S,), and for a ``downsampled`` cloud its points (N, 3), which the
    indices refer to."""
    arrays = dict(keypoints=features.keypoints, descriptors=features.descriptors, scores=features.scores,
                  seeds=features.seeds, keypoint_indices=features.keypoint_indices)
    if downsampled:
        arrays["points"] = cloud.points
    return arrays


def describe_arrays(extractor, path: str, voxel_size: float | None = None, seeds=None) -> dict[str, np.ndarray]:
    """The arrays ``graphite describe`` saves for one cloud file (see :func:`describe_record`)."""
    cloud = read_cloud_to_describe(path, voxel_size)
    return describe_record(extractor.compute(cloud, seeds), cloud, downsampled=voxel_size is not None)


def _describe_task(extractor, path: str, voxel_size: float | None, seeds) -> tuple[dict | None, str | None, float, list]:
    """(arrays or None, error or None, seconds, the GraphiteWarning messages raised), for the parent."""
    _single_thread()
    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", GraphiteWarning)
        try:
            arrays, error = describe_arrays(extractor, path, voxel_size, seeds), None
        except Exception as exc:  # one bad input must not stop the batch; the parent reports it
            arrays, error = None, _one_line(exc)
    notes = list(dict.fromkeys(str(w.message) for w in caught if issubclass(w.category, GraphiteWarning)))
    return arrays, error, time.perf_counter() - t0, notes


def _register_task(source: str, target: str, options: dict) -> tuple[dict | None, str | None, float, list]:
    _single_thread()
    t0 = time.perf_counter()
    try:
        record = register_record(source, target, **options)
        return record, None, time.perf_counter() - t0, record["warnings"]
    except Exception as exc:  # one bad pair must not stop the batch; the parent reports it
        return None, _one_line(exc), time.perf_counter() - t0, []


def register_record(source, target, *, voxel_size: float | None = None, device: str = "cpu", **register_options) -> dict:
    """Register one pair and return the JSON record ``register_many`` writes for it.

    ``device``: where the default extractor of a named model or weights file
    (:func:`~graphite_features.registration.default_extractor`) runs; the other keywords go to
    :func:`~graphite_features.register`.

    Keys: transformation (4x4 list), fitness, inlier_rmse, voxel_size (the one used),
    voxel_size_estimated, success (False for the failure signature: near-identity motion with
    fitness < 0.1) and warnings (the GraphiteWarning messages ``register`` gave, e.g. a fallback to
    one-way matches; ``register_many`` also re-issues them, prefixed with the pair).
    """
    from .io.conversion import as_point_set
    from .registration import estimate_voxel_size, features_on_device, register

    src, tgt = as_point_set(source, name="source"), as_point_set(target, name="target")
    voxel = estimate_voxel_size(src) if voxel_size is None else voxel_size
    register_options["features"] = features_on_device(register_options.get("features", "graphite"), voxel, device,
                                                      register_options.get("config"))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", GraphiteWarning)
        result = register(src, tgt, voxel_size=voxel_size, **register_options)
    notes = list(dict.fromkeys(str(w.message) for w in caught if issubclass(w.category, GraphiteWarning)))
    return {**result_record(result, voxel, estimated=voxel_size is None), "warnings": notes}


def result_record(result, voxel: float, *, estimated: bool) -> dict:
    """The JSON record of one registration (``graphite register --json``, ``register_many``).

    Keys: transformation (4x4 list), fitness, inlier_rmse, voxel_size (the one used),
    voxel_size_estimated and success (False for fitness 0 or the near-identity signature).
    """
    from .assessment import is_unregistered

    T = np.asarray(result.transformation)
    return {"transformation": T.tolist(), "fitness": result.fitness, "inlier_rmse": result.inlier_rmse,
            "voxel_size": voxel, "voxel_size_estimated": estimated,
            "success": result.fitness > 0 and not is_unregistered(T, result.fitness, voxel)}


# --------------------------------------------------------------------------- scheduling

def _run(tasks: list[tuple], fn: Callable, workers: int | None, client, on_done: Callable, desc: str,
         progress: bool, initial: tuple = ()) -> None:
    """Run ``fn(*initial, *task)`` for every task, calling ``on_done(i, value)`` in completion order.

    At most ``IN_FLIGHT_PER_WORKER`` tasks per worker are submitted at a time.
    """
    from tqdm.auto import tqdm

    with tqdm(total=len(tasks), desc=desc, unit="cloud" if desc == "describing" else "pair", file=sys.stderr,
              disable=None if progress else True, dynamic_ncols=True) as bar:
        def done(i, value):
            on_done(i, value)
            bar.update()

        if client is not None:
            _run_dask(tasks, fn, client, done, initial)
        else:
            _run_local(tasks, fn, workers, done, initial)


def _run_local(tasks, fn, workers: int | None, done, initial) -> None:
    import multiprocessing

    workers = min(workers or os.cpu_count() or 1, len(tasks))
    limit = IN_FLIGHT_PER_WORKER * workers
    todo = iter(enumerate(tasks))
    # spawn: a forked child inherits torch's and OpenMP's thread pools in an undefined state.
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        pending = {}

        def refill():
            for i, task in todo:
                try:
                    pending[pool.submit(fn, *initial, *task)] = i
                except BrokenProcessPool as exc:  # a worker died: the pool takes no more work
                    for j in [i] + [j for j, _ in todo]:
                        done(j, (None, f"not run: {_one_line(exc)}", 0.0, []))
                    return
                if len(pending) >= limit:
                    return

        refill()
        while pending:
            finished, _ = wait(pending, return_when=FIRST_COMPLETED)
            for future in finished:
                i = pending.pop(future)
                try:
                    value = future.result()
                except Exception as exc:  # the worker process died (killed, out of memory)
                    value = (None, f"worker failed: {_one_line(exc)}", 0.0, [])
                done(i, value)
            refill()


def _run_dask(tasks, fn, client, done, initial) -> None:
    from dask.distributed import as_completed

    workers = max(1, sum(client.nthreads().values()))
    limit = IN_FLIGHT_PER_WORKER * workers
    shared = [client.scatter(x, broadcast=True) for x in initial]  # e.g. the extractor: sent once
    todo = iter(enumerate(tasks))
    index = {}

    def submit(i, task):
        future = client.submit(fn, *shared, *task, pure=False)
        index[future.key] = i
        return future

    queue = as_completed([submit(i, t) for i, t in itertools.islice(todo, limit)])
    for future in queue:
        i = index.pop(future.key)
        try:
            value = future.result()
        except Exception as exc:  # the worker died or the task could not run there
            value = (None, f"worker failed: {_one_line(exc)}", 0.0, [])
        future.release()
        done(i, value)
        nxt = next(todo, None)
        if nxt is not None:
            queue.add(submit(*nxt))


def _dask_client(client):
    """(client, close_when_done) from a Client, a scheduler address, or None."""
    if client is None or not isinstance(client, (str, os.PathLike)):
        return client, False
    try:
        from dask.distributed import Client
    except ImportError:
        raise InvalidArgumentError("a Dask scheduler needs dask.distributed: pip install 'graphite-features[dask]'") from None
    try:
        return Client(str(client), timeout=f"{SCHEDULER_TIMEOUT_S}s"), True
    except OSError as exc:
        raise InvalidArgumentError(f"cannot reach the Dask scheduler at {str(client)!r}: {_one_line(exc)}") from exc


def _check_workers(workers) -> int | None:
    return None if workers is None else check_positive_int("workers", workers)


# --------------------------------------------------------------------------- public API

def _output_names(inputs: list[str], out_dir: Path) -> list[Path]:
    outputs = [out_dir / (Path(p).stem + ".npz") for p in inputs]
    seen: dict[Path, str] = {}
    for p, out in zip(inputs, outputs):
        if out in seen:
            raise InvalidArgumentError(f"inputs {seen[out]!r} and {p!r} would both be written to {str(out)!r}; "
                                       "rename one or describe them into different folders")
        seen[out] = p
    return outputs


def describe_many(inputs: Iterable[str | os.PathLike], out_dir: str | os.PathLike, *, workers: int | None = None,
                  client=None, extractor=None, voxel_size: float | None = None, seeds=None,
                  progress: bool = True) -> list[BatchItem]:
    """Describe every cloud file of ``inputs`` into ``out_dir/<name>.npz``, in parallel.

    Each output is what ``graphite describe INPUT -o <name>.npz`` writes: keypoints (S, 3),
    descriptors (S, 32), scores (S,), seeds (S,), keypoint_indices (S,), and with
    ``voxel_size`` the described points (N, 3); the arrays equal those of describing the file
    alone. A failing input gets a GraphiteWarning ending in "(skipped)" and an item with
    ``error`` set; the others go on. GraphiteWarnings raised on a worker are re-raised here,
    prefixed with the input's path.

    Args:
        inputs: cloud file paths (any format :func:`~graphite_features.read_point_cloud` reads);
            their file names (without suffix) must differ.
        out_dir: output folder (created if missing).
        workers: local worker processes (default: one per CPU core); ignored with ``client``.
        client: a ``dask.distributed.Client`` or a scheduler address ("tcp://host:8786") to run
            on a Dask cluster instead (needs the ``[dask]`` extra).
        extractor: the :class:`~graphite_features.GraphiteExtractor` to use (default: bundled
            weights and defaults); sent once to every worker.
        voxel_size: voxel-downsample every cloud first (cloud units).
        seeds: as in :meth:`~graphite_features.GraphiteExtractor.compute` (None, a count or "all").
        progress: show one progress bar over the inputs (on stderr, when it is a terminal).

    Returns:
        One :class:`BatchItem` per input, in input order (``summary``: patches, points).

    Raises:
        InvalidArgumentError: bad options, clashing output names, an unreachable scheduler.
    """
    from .extractor import GraphiteExtractor

    inputs = [str(p) for p in inputs]
    if not inputs:
        raise InvalidArgumentError("describe_many needs at least one input")
    if isinstance(seeds, (list, tuple, np.ndarray)):
        raise InvalidArgumentError("describe_many takes seeds as None, a count or 'all'; index lists belong to one cloud")
    workers = _check_workers(workers)
    voxel_size = None if voxel_size is None else check_positive("voxel_size", voxel_size)
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise InvalidArgumentError(f"output folder {str(out_dir)!r} is a file")
    outputs = _output_names(inputs, out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    extractor = GraphiteExtractor() if extractor is None else extractor
    items: list[BatchItem | None] = [None] * len(inputs)

    def on_done(i, value):
        arrays, error, seconds, notes = value
        for note in notes:  # the extractor's warnings on the worker, e.g. a cloud too dense for the radius
            warnings.warn(f"{inputs[i]}: {note}", GraphiteWarning, stacklevel=6)
        if error is None:
            np.savez(outputs[i], **arrays)
            summary = {"patches": len(arrays["seeds"]), "points": len(arrays["points"]) if "points" in arrays else None}
            items[i] = BatchItem(inputs[i], str(outputs[i]), None, seconds, summary)
        else:
            warnings.warn(f"{inputs[i]}: {error} (skipped)", GraphiteWarning, stacklevel=6)
            items[i] = BatchItem(inputs[i], None, error, seconds, {})

    client, close = _dask_client(client)
    try:
        _run([(p, voxel_size, seeds) for p in inputs], _describe_task, workers, client, on_done, "describing",
             progress, initial=(extractor,))
    finally:
        if close:
            client.close()
    return items


def register_many(pairs: Iterable[tuple[str | os.PathLike, str | os.PathLike]], output: str | os.PathLike, *,
                  workers: int | None = None, client=None, voxel_size: float | None = None, device: str = "cpu",
                  progress: bool = True, **register_options) -> list[BatchItem]:
    """Register every (source, target) pair of files, writing one JSON line per pair to ``output``.

    Lines come in input order; each holds source, target, and either transformation (4x4 list
    mapping source into target), fitness, inlier_rmse, voxel_size (the one used: given or
    estimated from the source), success (False for the failure signature: a near-identity
    motion with fitness < 0.1), seconds, or error (one line) for a pair that failed.

    Args:
        pairs: (source path, target path) tuples.
        output: the JSON-lines file to write (replaced).
        workers, client, progress: as in :func:`describe_many`.
        voxel_size: as in :func:`~graphite_features.register` (None: estimated per pair).
        device: where each worker runs the network of ``features`` given by name or file
            ("cpu", the default; "cuda", ...). A ``GraphiteExtractor`` runs on its own device.
        **register_options: more keywords of :func:`~graphite_features.register` (features:
            "graphite", "fpfh", a model name, a weights file or an extractor, which is sent to
            every worker; icp, seed, min_score, config, viewpoint, ...).

    Returns:
        One :class:`BatchItem` per pair, in input order (``summary``: fitness, voxel_size, success).
    """
    pairs = [(str(s), str(t)) for s, t in pairs]
    if not pairs:
        raise InvalidArgumentError("register_many needs at least one (source, target) pair")
    workers = _check_workers(workers)
    from .registration import check_features

    check_features(register_options.get("features", "graphite"))
    options = dict(register_options, voxel_size=None if voxel_size is None else check_positive("voxel_size", voxel_size),
                   device=device)
    output = Path(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    items: list[BatchItem | None] = [None] * len(pairs)
    lines: dict[int, str] = {}

    with open(output, "w") as f:
        written = iter(range(len(pairs)))
        nxt = [next(written, None)]

        def on_done(i, value):
            record, error, seconds, notes = value
            source, target = pairs[i]
            head = {"source": source, "target": target}
            for note in notes:  # register's warnings on the worker, e.g. a fallback to one-way matches
                warnings.warn(f"{source} -> {target}: {note}", GraphiteWarning, stacklevel=6)
            if error is None:
                lines[i] = json.dumps({**head, **record, "seconds": seconds})
                items[i] = BatchItem(f"{source} -> {target}", str(output), None, seconds,
                                     {k: record[k] for k in ("fitness", "voxel_size", "success")})
            else:
                warnings.warn(f"{source} -> {target}: {error} (skipped)", GraphiteWarning, stacklevel=6)
                lines[i] = json.dumps({**head, "error": error, "seconds": seconds})
                items[i] = BatchItem(f"{source} -> {target}", None, error, seconds, {})
            while nxt[0] is not None and nxt[0] in lines:  # keep input order, flush what is ready
                f.write(lines.pop(nxt[0]) + "\n")
                nxt[0] = next(written, None)
            f.flush()

        client, close = _dask_client(client)
        try:
            _run([(s, t, options) for s, t in pairs], _register_task, workers, client, on_done, "registering", progress)
        finally:
            if close:
                client.close()
    return items

