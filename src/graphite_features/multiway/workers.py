"""Where a reconstruction's tasks run: this process, one process pool kept for every stage, or a Dask cluster.

The pool is started once (each worker process imports torch, which takes seconds) and serves the
describing, registering and refining stages. At most two tasks per worker are in flight, which
bounds memory. A worker that dies (killed, out of memory) breaks the pool: the pool is started
again and the tasks it was running get one more try; a task that breaks it twice is reported as
failed. If no task of a stage could run at all, the stage raises
:class:`~graphite_features.errors.GraphiteError` (a script that starts workers must guard its entry
point with ``if __name__ == "__main__":``, as every ``spawn`` process pool needs).
"""

from __future__ import annotations

import multiprocessing
import os
import sys
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool

from ..batch import IN_FLIGHT_PER_WORKER, _one_line, _run_dask
from ..errors import GraphiteError
from ..threads import limit_threads
from . import tasks

#: Prefix of the error of a task whose worker died twice.
WORKER_DIED = "worker failed"


class Workers:
    """Runs task functions of :mod:`.tasks`: ``workers == 1`` here, else on a kept process pool, or on ``client`` (Dask).

    Use as a context manager; the pool is started on first use and shut down on exit.
    """

    def __init__(self, workers: int | None, client=None) -> None:
        self.count = workers or os.cpu_count() or 1
        self.client = client
        self._pool: ProcessPoolExecutor | None = None

    def __enter__(self) -> Workers:
        return self

    def __exit__(self, *exc) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def _fresh_pool(self) -> ProcessPoolExecutor:
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
        # spawn: a forked child inherits torch's and OpenMP's thread pools in an undefined state
        self._pool = ProcessPoolExecutor(self.count, mp_context=multiprocessing.get_context("spawn"))
        return self._pool

    def run(self, jobs: list[tuple], fn: Callable, head: tuple, desc: str, progress: bool, on_done: Callable[[int, tuple], None]) -> None:
        """``fn(*head, *job)`` for every job; ``on_done(k, (value, error, seconds, notes))`` in completion order, with a progress bar."""
        if not jobs:
            return
        from tqdm.auto import tqdm

        unit = "scan" if desc in ("reading", "describing") else "pair"
        with tqdm(total=len(jobs), desc=desc, unit=unit, file=sys.stderr, disable=None if progress else True, dynamic_ncols=True) as bar:
            def done(k: int, value: tuple) -> None:
                on_done(k, value)
                bar.update()

            if self.client is not None:
                _run_dask(jobs, tasks.worker_task, self.client, done, (fn, *head))
            elif self.count == 1:
                with limit_threads(1, open3d=True):
                    for k, job in enumerate(jobs):
                        done(k, tasks.run_task(fn, *head, *job))
            else:
                self._run_pool(jobs, fn, head, done, desc)

    def _run_pool(self, jobs, fn, head, done, desc: str) -> None:
        pool = self._pool or self._fresh_pool()
        todo = list(range(len(jobs)))[::-1]  # popped from the end: input order
        tries = dict.fromkeys(range(len(jobs)), 0)
        pending: dict = {}
        ran = breaks = 0
        limit = IN_FLIGHT_PER_WORKER * self.count

        def died(k: int, exc: BaseException) -> None:
            if tries[k] < 2:
                todo.append(k)
            else:
                done(k, (None, f"{WORKER_DIED}: {_one_line(exc)}", 0.0, []))

        while todo or pending:
            while todo and len(pending) < limit:
                k = todo.pop()
                tries[k] += 1
                pending[pool.submit(tasks.worker_task, fn, *head, *jobs[k])] = k
            finished, _ = wait(pending, return_when=FIRST_COMPLETED)
            broken = None
            for future in finished:
                k = pending.pop(future)
                try:
                    value = future.result()
                except BrokenProcessPool as exc:
                    broken = exc
                    died(k, exc)
                    continue
                except Exception as exc:  # the task could not be sent or its result not read back
                    value = (None, f"{WORKER_DIED}: {_one_line(exc)}", 0.0, [])
                ran += 1
                done(k, value)
            if broken is not None:
                for future, k in list(pending.items()):  # everything in flight died with the pool
                    future.cancel()
                    del pending[future]
                    died(k, broken)
                breaks += 1
                if ran == 0 and breaks >= 2:
                    raise GraphiteError(f"the worker processes for {desc} could not start or all died; a script that calls "
                                        "reconstruct with workers > 1 must guard its entry point with if __name__ == '__main__':")
                pool = self._fresh_pool()
