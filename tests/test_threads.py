"""Thread policy: num_threads on the extractor, register and the CLI; the caller's settings restored."""

from __future__ import annotations

import io
import json
import threading
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
import torch
from conftest import data_path

import graphite_features as gf
from graphite_features import cli, threads
from graphite_features import registration as registration_module
from graphite_features.errors import InvalidArgumentError


@pytest.fixture()
def caller_threads():
    """The caller runs torch on 2 threads and Open3D on 2; restored after the test whatever happens."""
    before, before_o3d = torch.get_num_threads(), o3d.utility.get_max_threads()
    torch.set_num_threads(2)
    o3d.utility.set_max_threads(2)
    yield 2
    torch.set_num_threads(before)
    o3d.utility.set_max_threads(before_o3d)


def test_extractor_runs_on_the_asked_threads_and_restores_the_callers(random_net, duck_cloud, caller_threads, seen_threads):
    ext = gf.GraphiteExtractor(weights=random_net, patch_radius=0.3, patch_size=128, num_seeds=40, num_threads=1)
    ext.compute(duck_cloud)
    ext.compute_descriptors(duck_cloud)
    ext.describe(ext.prepare(duck_cloud), np.arange(10))
    assert seen_threads and set(seen_threads) == {1}
    assert torch.get_num_threads() == caller_threads
    assert o3d.utility.get_max_threads() == caller_threads


@pytest.mark.parametrize("num_threads", [1, 2])
def test_settings_restored_after_an_exception(random_net, duck_cloud, caller_threads, num_threads):
    ext = gf.GraphiteExtractor(weights=random_net, patch_radius=0.3, patch_size=128, num_seeds=40, num_threads=num_threads,
                               batch_size=4)

    def fail(done, total):
        raise KeyboardInterrupt  # e.g. the user pressing Ctrl-C in a progress callback

    with pytest.raises(KeyboardInterrupt):
        ext.compute(duck_cloud, progress=fail)
    assert torch.get_num_threads() == caller_threads
    assert o3d.utility.get_max_threads() == caller_threads
    assert not [t.name for t in threading.enumerate() if t.name.startswith("graphite-batch")]  # the pool is gone


def test_register_restores_settings_also_after_an_exception(random_net, duck_cloud, caller_threads, monkeypatch):
    src = duck_cloud[:, :3]
    ext = gf.GraphiteExtractor(weights=random_net, patch_size=128)
    gf.register(src, src + 0.01, voxel_size=0.05, features=ext.replace(num_seeds=60), num_threads=1)
    assert torch.get_num_threads() == caller_threads and o3d.utility.get_max_threads() == caller_threads

    def broken_match(*args, **kwargs):
        raise RuntimeError("boom")

    monkeypatch.setattr(registration_module, "match_correspondences", broken_match)
    with pytest.raises(RuntimeError, match="boom"):
        gf.register(src, src + 0.01, voxel_size=0.05, features="fpfh", num_threads=1)
    assert torch.get_num_threads() == caller_threads and o3d.utility.get_max_threads() == caller_threads


def test_results_do_not_depend_on_the_thread_count(random_net, duck_cloud):
    one, two = (gf.GraphiteExtractor(weights=random_net, patch_radius=0.3, patch_size=128, num_seeds=120, num_threads=n)
                .compute(duck_cloud) for n in (1, 2))
    np.testing.assert_array_equal(one.seeds, two.seeds)
    np.testing.assert_array_equal(one.keypoint_indices, two.keypoint_indices)
    np.testing.assert_array_equal(one.descriptors, two.descriptors)  # two threads: two one-thread batches at once
    np.testing.assert_array_equal(one.scores, two.scores)


@pytest.mark.slow
def test_register_on_the_real_pair_does_not_depend_on_the_thread_count():
    folder = data_path("scans", "3dmatch_pair")
    src, ref = np.load(folder / "src.npy"), np.load(folder / "ref.npy")
    one, two = (gf.register(src, ref, voxel_size=0.05, features="fpfh", num_threads=n).transformation for n in (1, 2))
    np.testing.assert_allclose(one, two, atol=1e-9)


def test_default_takes_the_idle_cores_and_the_callers_setting_as_ceiling(random_net, duck_cloud, caller_threads,
                                                                        seen_threads, monkeypatch):
    monkeypatch.setattr(threads, "usable_cores", lambda: 4)
    monkeypatch.setattr(threads, "busy_cores_elsewhere", lambda: 3)
    assert threads.resolve_num_threads(None) == 1
    ext = gf.GraphiteExtractor(weights=random_net, patch_radius=0.3, patch_size=128, num_seeds=20)
    ext.compute(duck_cloud)
    assert set(seen_threads) == {1}
    monkeypatch.setattr(threads, "busy_cores_elsewhere", lambda: 0)
    assert threads.resolve_num_threads(None) == caller_threads  # 4 idle cores, but the caller asked torch for 2
    monkeypatch.setattr(threads, "busy_cores_elsewhere", lambda: 9)
    assert threads.resolve_num_threads(None) == 1  # never fewer than one
    assert threads.resolve_num_threads(3) == 3  # a number is used as given


class _FakeLoadavg:
    """Serves /proc/loadavg with the given runnable counts, one per read; other files are real."""

    def __init__(self, monkeypatch, running: list[int]):
        self.running, self.reads = list(running), 0
        real_open = open

        def fake_open(path, *args, **kwargs):
            if path != "/proc/loadavg":
                return real_open(path, *args, **kwargs)
            count = self.running[min(self.reads, len(self.running) - 1)]
            self.reads += 1
            return io.StringIO(f"0.50 0.40 0.30 {count}/321 4242\n")

        monkeypatch.setattr(threads, "open", fake_open, raising=False)


@pytest.mark.parametrize(
    ("own", "running", "expected"),
    [(1, [2, 2, 2], 1),  # one busy process elsewhere: counted
     (1, [1, 1, 1], 0),  # only this process runs
     (3, [5, 5, 5], 2),  # this process's own running threads are not counted
     (1, [4, 1, 4], 0),  # a process that ran for one sample only is not counted (the fewest is taken)
     (2, [1, 1, 1], 0)],  # never below 0
)
def test_busy_processes_elsewhere_are_counted(monkeypatch, own, running, expected):
    """Read from a fake /proc/loadavg, so the count does not depend on what else the machine runs."""
    monkeypatch.setattr(threads, "_own_running_threads", lambda: own)
    fake = _FakeLoadavg(monkeypatch, running)
    assert threads.busy_cores_elsewhere(samples=3, interval_s=0) == expected
    assert fake.reads == 3


def test_idle_cores_follow_the_busy_count(monkeypatch, caller_threads):
    monkeypatch.setattr(threads, "usable_cores", lambda: 2)
    monkeypatch.setattr(threads, "_own_running_threads", lambda: 1)
    _FakeLoadavg(monkeypatch, [2])  # one busy process elsewhere: one of the two cores is left
    assert threads.resolve_num_threads(None) == 1
    _FakeLoadavg(monkeypatch, [1])  # nothing elsewhere: both, the caller's torch setting
    assert threads.resolve_num_threads(None) == caller_threads == 2


def test_unreadable_loadavg_counts_nothing(monkeypatch):
    def broken(path, *args, **kwargs):
        raise OSError("no /proc here")

    monkeypatch.setattr(threads, "open", broken, raising=False)
    assert threads.busy_cores_elsewhere() == 0


@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="counts come from Linux's /proc")
def test_own_running_threads_on_this_machine():
    """The real /proc: the thread reading its own state is running, whatever else the machine does."""
    assert threads._own_running_threads() >= 1
    assert threads.busy_cores_elsewhere() >= 0 and threads.usable_cores() >= 1


@pytest.mark.parametrize("bad", [0, -1, 1.5, "2", True])
def test_bad_num_threads(random_net, duck_cloud, bad):
    with pytest.raises(InvalidArgumentError, match="num_threads"):
        gf.GraphiteExtractor(weights=random_net, num_threads=bad)
    with pytest.raises(InvalidArgumentError, match="num_threads"):
        gf.register(duck_cloud[:, :3], duck_cloud[:, :3], voxel_size=0.05, features="fpfh", num_threads=bad)


def test_replace_keeps_num_threads(random_net):
    ext = gf.GraphiteExtractor(weights=random_net, num_threads=1)
    assert ext.replace(patch_radius=0.5).options.num_threads == 1


def test_cli_threads_option(capsys, tmp_path, caller_threads, monkeypatch):
    folder = data_path("scans", "3dmatch_pair")
    inside = []
    real_limit = registration_module.limit_threads

    def recording(n, **kwargs):
        inside.append(n)
        return real_limit(n, **kwargs)

    monkeypatch.setattr(registration_module, "limit_threads", recording)
    status = cli.main(["register", str(folder / "src.npy"), str(folder / "ref.npy"), "--features", "fpfh",
                       "--voxel-size", "0.05", "--threads", "1", "--json"])
    out, err = capsys.readouterr()
    assert status == 0, err
    assert inside and set(inside) == {1}  # every stage of register ran on the one thread asked for
    assert np.array(json.loads(out)["transformation"]).shape == (4, 4)
    assert torch.get_num_threads() == caller_threads
    status = cli.main(["describe", str(folder / "src.npy"), "-o", str(tmp_path / "d.npz"), "--threads", "0"])
    _, err = capsys.readouterr()
    assert status == 1 and "num_threads" in err and len(err.strip().splitlines()) == 1


def test_overlapping_calls_from_python_threads_share_one_setting_and_restore_it():
    import threading

    from graphite_features.threads import limit_threads

    before = torch.get_num_threads()
    inside, go = [], threading.Barrier(3)

    def work(n):
        with limit_threads(n, open3d=True) as in_force:
            go.wait()  # all three blocks overlap here
            inside.append((in_force, torch.get_num_threads()))
            go.wait()

    threads = [threading.Thread(target=work, args=(n,)) for n in (1, 2, 3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len({count for pair in inside for count in pair}) == 1  # one count in force for all of them
    assert torch.get_num_threads() == before


def test_the_harness_runs_pairs_on_one_thread_and_restores_the_callers_count():
    """graphite_bench.realscan's in-process runner goes through limit_threads, not its own setter."""
    from graphite_bench import realscan

    previous = torch.get_num_threads()
    with realscan._job_runner(("context",), workers=1):
        assert torch.get_num_threads() == 1 and realscan._CONTEXT == ("context",)
    assert torch.get_num_threads() == previous and realscan._CONTEXT == ()


def test_open3d_count_of_its_own_and_the_limit_seen_from_inside(caller_threads):
    assert not threads.inside_thread_limit()
    with threads.limit_threads(1, open3d_threads=2) as in_force:
        assert in_force == 1 and torch.get_num_threads() == 1 and o3d.utility.get_max_threads() == 2
        assert threads.inside_thread_limit()
    assert not threads.inside_thread_limit()
    assert torch.get_num_threads() == caller_threads and o3d.utility.get_max_threads() == caller_threads


def test_two_threads_run_batches_side_by_side_unless_inside_a_limit(random_net, duck_cloud, caller_threads, seen_threads):
    ext = gf.GraphiteExtractor(weights=random_net, patch_radius=0.3, patch_size=128, num_seeds=64, batch_size=8, num_threads=2)
    alone = ext.compute(duck_cloud)
    pool_threads = {name for name in seen_threads.names if name.startswith("graphite-batch")}
    # at most the two threads asked, each batch on one torch thread (which pool thread takes a batch is the scheduler's choice)
    assert 1 <= len(pool_threads) <= 2 and set(seen_threads) == {1}
    seen_threads.clear()
    with threads.limit_threads(1):
        inside = ext.compute(duck_cloud)
    assert not any(name.startswith("graphite-batch") for name in seen_threads.names)  # the caller's limit holds
    np.testing.assert_array_equal(alone.descriptors, inside.descriptors)
    assert torch.get_num_threads() == caller_threads and o3d.utility.get_max_threads() == caller_threads
