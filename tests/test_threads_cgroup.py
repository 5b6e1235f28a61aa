"""usable_cores honours a container's cgroup CPU quota (v2 cpu.max, v1 cfs quota/period), read from fake cgroup folders."""

from __future__ import annotations

import os

import pytest

from graphite_features import threads


def _write(root, files: dict[str, str]) -> str:
    for name, text in files.items():
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return str(root)


@pytest.mark.parametrize(
    ("cpu_max", "expected"),
    [("200000 100000\n", 2), ("150000 100000\n", 2), ("50000 100000\n", 1), ("100000 100000", 1), ("800000 100000\n", 8),
     ("max 100000\n", None)],
)
def test_cgroup_v2_cpu_max(tmp_path, cpu_max, expected):
    assert threads._cgroup_cpu_limit(_write(tmp_path, {"cpu.max": cpu_max})) == expected


@pytest.mark.parametrize(
    ("quota", "period", "expected"),
    [("200000\n", "100000\n", 2), ("250000", "100000", 3), ("10000", "100000", 1), ("-1\n", "100000\n", None)],
)
def test_cgroup_v1_cfs_quota(tmp_path, quota, period, expected):
    root = _write(tmp_path, {"cpu/cpu.cfs_quota_us": quota, "cpu/cpu.cfs_period_us": period})
    assert threads._cgroup_cpu_limit(root) == expected


def test_cgroup_v1_combined_controller_folder(tmp_path):
    root = _write(tmp_path, {"cpu,cpuacct/cpu.cfs_quota_us": "300000", "cpu,cpuacct/cpu.cfs_period_us": "100000"})
    assert threads._cgroup_cpu_limit(root) == 3


def test_cgroup_v2_takes_precedence_over_v1(tmp_path):
    root = _write(tmp_path, {"cpu.max": "100000 100000", "cpu/cpu.cfs_quota_us": "400000", "cpu/cpu.cfs_period_us": "100000"})
    assert threads._cgroup_cpu_limit(root) == 1


def test_missing_cgroup_files_mean_no_limit(tmp_path):
    assert threads._cgroup_cpu_limit(str(tmp_path)) is None
    assert threads._cgroup_cpu_limit(str(tmp_path / "does-not-exist")) is None
    # v1 quota without its period
    assert threads._cgroup_cpu_limit(_write(tmp_path / "half", {"cpu/cpu.cfs_quota_us": "200000"})) is None


@pytest.mark.parametrize(
    "files",
    [{"cpu.max": ""}, {"cpu.max": "lots 100000"}, {"cpu.max": "200000"}, {"cpu.max": "200000 0"}, {"cpu.max": "1 2 3"},
     {"cpu.max": "0 100000"}, {"cpu/cpu.cfs_quota_us": "abc", "cpu/cpu.cfs_period_us": "100000"},
     {"cpu/cpu.cfs_quota_us": "200000", "cpu/cpu.cfs_period_us": ""}],
)
def test_malformed_cgroup_files_mean_no_limit(tmp_path, files):
    assert threads._cgroup_cpu_limit(_write(tmp_path, files)) is None


def test_limit_is_read_once_per_root(tmp_path):
    root = _write(tmp_path, {"cpu.max": "200000 100000"})
    assert threads._cgroup_cpu_limit(root) == 2
    (tmp_path / "cpu.max").write_text("max 100000")
    assert threads._cgroup_cpu_limit(root) == 2  # cached
    threads._cgroup_cpu_limit.cache_clear()
    assert threads._cgroup_cpu_limit(root) is None


def _affinity() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


@pytest.mark.parametrize(("limit", "expected"), [(None, "affinity"), (1, 1), (10_000, "affinity")])
def test_usable_cores_is_min_of_affinity_and_quota(monkeypatch, limit, expected):
    monkeypatch.setattr(threads, "_cgroup_cpu_limit", lambda: limit)
    assert threads.usable_cores() == (_affinity() if expected == "affinity" else expected)


def test_usable_cores_on_this_machine_never_exceeds_affinity():
    cores = threads.usable_cores()
    assert 1 <= cores <= _affinity()
    limit = threads._cgroup_cpu_limit()
    assert cores == (_affinity() if limit is None else min(_affinity(), limit))
