"""How many CPU threads the library uses, and running code under that count.

On a machine where other processes keep cores busy, torch's default (one thread per core)
oversubscribes the CPU: every parallel operation ends in a barrier that waits for the thread
the scheduler put aside, and ``register`` took 32-36 s instead of 5 s with one busy process on
two cores. The default here takes only the cores that are idle when a call starts.
"""

from __future__ import annotations

import contextlib
import functools
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import open3d as o3d
import torch

from .errors import check_positive_int


def usable_cores() -> int:
    """CPU cores this process may use: its affinity mask where the OS has one, capped by the
    container's cgroup CPU quota (:func:`_cgroup_cpu_limit`), at least 1."""
    try:
        cores = max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        cores = max(1, os.cpu_count() or 1)
    quota = _cgroup_cpu_limit()
    return cores if quota is None else min(cores, quota)


@functools.cache
def _cgroup_cpu_limit(root: str = "/sys/fs/cgroup") -> int | None:
    """The CPUs a cgroup CPU quota allows (quota / period, rounded up, at least 1), or None
    where there is no quota or no readable cgroup files under ``root``.

    cgroup v2 ``cpu.max`` ("max 100000": no limit, "200000 100000": 2 CPUs) is read first, then
    cgroup v1 ``cpu/cpu.cfs_quota_us`` and ``cpu.cfs_period_us`` (quota -1: no limit). Only the
    files at ``root`` are read, which is the container's own cgroup in Docker and Kubernetes
    (cgroup namespaces). Cached: the files are read once per ``root``.
    """
    base = Path(root)
    try:
        words = (base / "cpu.max").read_text().split()
    except OSError:
        words = None
    if words is not None:
        if len(words) != 2 or words[0] == "max":
            return None
        return _cpus_from_quota(words[0], words[1])
    for folder in ("cpu", "cpu,cpuacct"):
        try:
            quota = (base / folder / "cpu.cfs_quota_us").read_text().strip()
            period = (base / folder / "cpu.cfs_period_us").read_text().strip()
        except OSError:
            continue
        return _cpus_from_quota(quota, period)
    return None


def _cpus_from_quota(quota: str, period: str) -> int | None:
    """ceil(quota / period), at least 1; None for no limit (a negative quota) or malformed values."""
    try:
        q, p = int(quota), int(period)
    except ValueError:
        return None
    if q <= 0 or p <= 0:
        return None
    return max(1, -(-q // p))


def _own_running_threads() -> int:
    """Threads of this process in the running state (Linux ``/proc/self/task``)."""
    count = 0
    for task in os.listdir("/proc/self/task"):
        try:
            with open(f"/proc/self/task/{task}/stat") as f:
                state = f.read().rsplit(")", 1)[1].split()[0]
        except (OSError, IndexError):
            continue
        count += state == "R"
    return count


def busy_cores_elsewhere(samples: int = 3, interval_s: float = 0.002) -> int:
    """Cores kept busy by other processes right now: runnable threads on the machine
    (``/proc/loadavg``) less this process's own, the fewest over a few samples (so a
    short-lived process does not count). 0 where the OS does not expose the counts."""
    try:
        seen = []
        for i in range(samples):
            if i:
                time.sleep(interval_s)
            with open("/proc/loadavg") as f:
                running = int(f.read().split()[3].split("/")[0])
            seen.append(running - _own_running_threads())
        return max(0, min(seen))
    except (OSError, ValueError, IndexError):
        return 0


def resolve_num_threads(num_threads: int | None) -> int:
    """The thread count for a call: ``num_threads`` as given, or with None the idle cores.

    Args:
        num_threads: an int >= 1 (used as given), or None: the cores not kept busy by other
            processes when the call starts (:func:`busy_cores_elsewhere`), at least 1 and at
            most ``torch.get_num_threads()`` (the caller's torch setting is a ceiling).

    Raises:
        InvalidArgumentError: ``num_threads`` is not None or an integer >= 1.
    """
    if num_threads is not None:
        return check_positive_int("num_threads", num_threads)
    idle = usable_cores() - busy_cores_elsewhere()
    return max(1, min(torch.get_num_threads(), idle))


_lock = threading.Lock()
_active = 0
_saved: tuple[int, int] = (0, 0)


@contextlib.contextmanager
def limit_threads(num_threads: int, *, open3d: bool = False, open3d_threads: int | None = None):
    """Run the block with torch (and with ``open3d``, Open3D) on ``num_threads`` threads, or Open3D on
    ``open3d_threads`` where given, restoring the caller's settings afterwards, also when the block raises.

    Thread counts are process-wide, so calls that overlap (nested, or from several Python threads
    at once) share the setting of the first of them, and the caller's settings come back when the
    last one ends: changing the count while another call computes would change that call's
    arithmetic, and interleaved restores would leave a wrong count behind.

    Yields:
        The torch thread count in force for the block.
    """
    global _active, _saved
    with _lock:
        if _active == 0:
            _saved = (torch.get_num_threads(), o3d.utility.get_max_threads())
            if num_threads != _saved[0]:
                torch.set_num_threads(num_threads)
            if open3d_threads is not None:
                o3d.utility.set_max_threads(open3d_threads)
            elif open3d:
                o3d.utility.set_max_threads(num_threads)
        in_force = torch.get_num_threads()
        _active += 1
    try:
        yield in_force
    finally:
        with _lock:
            _active -= 1
            if _active == 0:
                previous, previous_o3d = _saved
                if torch.get_num_threads() != previous:
                    torch.set_num_threads(previous)
                if o3d.utility.get_max_threads() != previous_o3d:
                    o3d.utility.set_max_threads(previous_o3d)


def inside_thread_limit() -> bool:
    """Whether a :func:`limit_threads` block is running (in any Python thread of this process):
    a call made inside one keeps that block's setting."""
    with _lock:
        return _active > 0


@contextlib.contextmanager
def one_thread_workers(workers: int, *, open3d_threads: int, name: str):
    """A pool of ``workers`` Python threads with torch on one thread, or None where there is none.

    Much of describing is numpy and scipy code that uses one core whatever torch's setting, so
    whole one-thread jobs side by side use the cores better than one job on all of them, and each
    job gives the one-thread result. Yields None (run one job after the other, in the caller's
    block) for fewer than two workers, or inside another :func:`limit_threads` block, whose
    setting holds (also when another Python thread's call set it first). Queued jobs are dropped
    when the block raises.

    Args:
        workers: pool size. open3d_threads: Open3D's thread count in the block. name: the pool
            threads' name prefix.
    """
    if workers < 2 or inside_thread_limit():
        yield None
        return
    with limit_threads(1, open3d_threads=open3d_threads) as in_force:
        if in_force != 1:
            yield None
            return
        pool = ThreadPoolExecutor(workers, thread_name_prefix=name)
        try:
            yield pool
        finally:  # on an error (a Ctrl-C in a progress callback) the queued jobs are dropped
            pool.shutdown(cancel_futures=True)
