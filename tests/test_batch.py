"""Many clouds at once: describe_many / register_many on a process pool and on a Dask cluster.

Small on purpose (the CI machine has 2 cores): a few thousand points per cloud, a few seeds,
two workers. Every output is compared with describing that file alone.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import data_path

import graphite_features as gf
from graphite_features import cli
from graphite_features.errors import InvalidArgumentError
from graphite_features.registration import estimate_voxel_size
from graphite_features.weights import save_weights

SEEDS = 12
PATCH = 128


@pytest.fixture(scope="module")
def clouds(tmp_path_factory):
    """Two small real clouds (every 8th point of the 3DMatch pair) and one broken file."""
    folder = tmp_path_factory.mktemp("clouds")
    paths = []
    for name in ("src", "ref"):
        pts = np.load(data_path("scans", "3dmatch_pair", f"{name}.npy"))[::8]
        np.save(folder / f"{name}.npy", pts)
        paths.append(folder / f"{name}.npy")
    (folder / "broken.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\nxx")
    return paths, folder / "broken.ply"


@pytest.fixture(scope="module")
def extractor(random_net):
    # 128 points: at the model's radius, 64-point patches of these clouds would be "too dense" (a GraphiteWarning)
    return gf.GraphiteExtractor(weights=random_net, patch_size=PATCH, num_seeds=SEEDS)


@pytest.fixture(scope="module")
def weights_file(random_net, tmp_path_factory):
    return save_weights(random_net, tmp_path_factory.mktemp("w") / "random.pt")


def assert_same_as_alone(npz_path, extractor, cloud_path):
    alone = extractor.compute(cloud_path)
    with np.load(npz_path) as z:
        np.testing.assert_array_equal(z["descriptors"], alone.descriptors)
        np.testing.assert_array_equal(z["keypoints"], alone.keypoints)
        np.testing.assert_array_equal(z["scores"], alone.scores)
        np.testing.assert_array_equal(z["seeds"], alone.seeds)
        np.testing.assert_array_equal(z["keypoint_indices"], alone.keypoint_indices)


@pytest.mark.slow
def test_describe_many_on_a_process_pool_skips_a_broken_input(tmp_path, clouds, extractor):
    good, broken = clouds
    inputs = [good[0], broken, good[1]]
    with pytest.warns(gf.GraphiteWarning, match=r"broken.ply: .*could not be read.*skipped"):
        items = gf.describe_many(inputs, tmp_path / "out", workers=2, extractor=extractor, progress=False)
    assert [item.input for item in items] == [str(p) for p in inputs]  # input order
    assert [item.ok for item in items] == [True, False, True]
    assert items[1].output is None and "could not be read" in items[1].error
    for item, path in ((items[0], good[0]), (items[2], good[1])):
        assert item.output == str(tmp_path / "out" / f"{path.stem}.npz") and item.summary["patches"] == SEEDS
        assert_same_as_alone(item.output, extractor, path)
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["ref.npz", "src.npz"]


def test_describe_many_refuses_clashing_names_and_bad_options(tmp_path, clouds, extractor):
    good, _ = clouds
    other = tmp_path / "again"
    other.mkdir()
    (other / "src.npy").write_bytes(good[0].read_bytes())
    with pytest.raises(InvalidArgumentError, match="would both be written"):
        gf.describe_many([good[0], other / "src.npy"], tmp_path / "out", extractor=extractor)
    with pytest.raises(InvalidArgumentError, match="workers"):
        gf.describe_many(good, tmp_path / "out", workers=0, extractor=extractor)
    with pytest.raises(InvalidArgumentError, match="at least one input"):
        gf.describe_many([], tmp_path / "out")
    assert not (tmp_path / "out").exists()  # refused before any work


@pytest.mark.slow
def test_cli_describes_many_clouds_into_a_folder(capsys, tmp_path, clouds, extractor, weights_file):
    good, broken = clouds
    out = tmp_path / "described"
    status = cli.main(["describe", str(good[0]), str(good[1]), str(broken), "-o", str(out), "--workers", "2",
                       "--seeds", str(SEEDS), "--patch-size", str(PATCH), "--weights", str(weights_file)])
    stdout, err = capsys.readouterr()
    assert status == 1  # one input failed; the others were written
    assert [line for line in err.splitlines() if "error:" in line] == [
        line for line in err.splitlines() if str(broken) in line and "skipped" in line]
    assert "described 2 of 3 clouds" in stdout and "(1 failed)" in stdout
    for path in good:
        assert_same_as_alone(out / f"{path.stem}.npz", extractor, path)
    # the single-input form is unchanged: its file equals the many-input one
    single = tmp_path / "single.npz"
    assert cli.main(["describe", str(good[0]), "-o", str(single), "--seeds", str(SEEDS), "--patch-size", str(PATCH),
                     "--weights", str(weights_file), "-q"]) == 0
    with np.load(single) as a, np.load(out / "src.npz") as b:
        assert a.files == b.files
        for key in a.files:
            np.testing.assert_array_equal(a[key], b[key])


def test_cli_many_inputs_options_need_several_clouds(capsys, tmp_path, clouds):
    good, _ = clouds
    status = cli.main(["describe", str(good[0]), "-o", str(tmp_path / "x.npz"), "--workers", "2"])
    assert status == 1 and "give more than one input" in capsys.readouterr().err
    status = cli.main(["describe", str(good[0]), str(good[1]), "-o", str(tmp_path), "--plot", "kp.png"])
    assert status == 1 and "single input" in capsys.readouterr().err


@pytest.mark.slow
def test_register_many_writes_one_json_line_per_pair(tmp_path, clouds):
    good, broken = clouds
    pairs = [(good[0], good[1]), (good[0], broken), (good[1], good[0])]
    output = tmp_path / "poses.jsonl"
    with pytest.warns(gf.GraphiteWarning, match="broken.ply"):
        items = gf.register_many(pairs, output, workers=2, features="fpfh", progress=False)
    lines = [json.loads(line) for line in output.read_text().splitlines()]
    assert [(r["source"], r["target"]) for r in lines] == [(str(s), str(t)) for s, t in pairs]
    assert "error" in lines[1] and not items[1].ok
    for i in (0, 2):
        record = lines[i]
        alone = gf.register(pairs[i][0], pairs[i][1], features="fpfh")  # same seed, same solver
        np.testing.assert_allclose(record["transformation"], np.asarray(alone.transformation), atol=1e-9)
        assert record["voxel_size"] == pytest.approx(estimate_voxel_size(pairs[i][0]))
        assert isinstance(record["success"], bool) and items[i].summary["fitness"] == record["fitness"]


@pytest.fixture(scope="module")
def dask_cluster():
    distributed = pytest.importorskip("dask.distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        yield cluster


@pytest.mark.slow
def test_describe_many_on_a_dask_cluster(tmp_path, clouds, extractor, dask_cluster):
    from dask.distributed import Client

    good, broken = clouds
    with Client(dask_cluster) as client:
        with pytest.warns(gf.GraphiteWarning, match="broken.ply"):
            items = gf.describe_many([good[0], broken, good[1]], tmp_path, client=client, extractor=extractor,
                                     progress=False)
    assert [item.ok for item in items] == [True, False, True]
    for path in good:
        assert_same_as_alone(tmp_path / f"{path.stem}.npz", extractor, path)
    # warnings raised on a worker come back, naming the input
    with pytest.warns(gf.GraphiteWarning, match=rf"{good[0]}: patch_radius=0.01 holds fewer than 4 points"):
        gf.describe_many(good[:1], tmp_path / "tiny", client=dask_cluster.scheduler_address,
                         extractor=extractor.replace(patch_radius=0.01), progress=False)


@pytest.mark.slow
def test_cli_and_register_many_reach_a_scheduler_by_address(capsys, tmp_path, clouds, dask_cluster, weights_file,
                                                           extractor):
    good, _ = clouds
    address = dask_cluster.scheduler_address
    status = cli.main(["describe", str(good[0]), str(good[1]), "-o", str(tmp_path), "--scheduler", address,
                       "--seeds", str(SEEDS), "--patch-size", str(PATCH), "--weights", str(weights_file), "-q"])
    assert status == 0, capsys.readouterr().err
    for path in good:
        assert_same_as_alone(tmp_path / f"{path.stem}.npz", extractor, path)
    items = gf.register_many([(good[0], good[1])], tmp_path / "poses.jsonl", client=address, features="fpfh",
                             progress=False)
    record = json.loads((tmp_path / "poses.jsonl").read_text())
    assert items[0].ok and isinstance(record["success"], bool)
    alone = gf.register(good[0], good[1], features="fpfh")  # what the worker ran, here
    np.testing.assert_allclose(record["transformation"], np.asarray(alone.transformation), atol=1e-9)


def test_unreachable_scheduler_is_one_clear_error(tmp_path, clouds, monkeypatch):
    pytest.importorskip("dask.distributed")
    from graphite_features import batch

    monkeypatch.setattr(batch, "SCHEDULER_TIMEOUT_S", 1)
    good, _ = clouds
    with pytest.raises(InvalidArgumentError, match="cannot reach the Dask scheduler"):
        gf.describe_many(good, tmp_path, client="tcp://127.0.0.1:1")


class _CountingPool:
    """Stands in for ProcessPoolExecutor (threads, no spawn) and records how many tasks are in flight."""

    peak = 0
    break_after = None

    def __init__(self, workers, mp_context=None):
        from concurrent.futures import ThreadPoolExecutor

        self._pool = ThreadPoolExecutor(workers)
        self._in_flight = 0
        self._submitted = 0

    def submit(self, fn, *args):
        from concurrent.futures.process import BrokenProcessPool

        if self.break_after is not None and self._submitted >= self.break_after:
            raise BrokenProcessPool("a child process terminated abruptly")
        self._submitted += 1
        self._in_flight += 1
        type(self).peak = max(type(self).peak, self._in_flight)
        future = self._pool.submit(fn, *args)
        future.add_done_callback(lambda _: setattr(self, "_in_flight", self._in_flight - 1))
        return future

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._pool.shutdown()


def _slow_square(x):
    import time

    time.sleep(0.01)
    return x * x


def test_local_pool_bounds_the_tasks_in_flight(monkeypatch):
    from graphite_features import batch

    monkeypatch.setattr(batch, "ProcessPoolExecutor", _CountingPool)
    _CountingPool.peak, _CountingPool.break_after = 0, None
    results = {}
    batch._run_local([(i,) for i in range(40)], _slow_square, 3, lambda i, v: results.setdefault(i, v), ())
    assert results == {i: i * i for i in range(40)}
    assert 3 <= _CountingPool.peak <= batch.IN_FLIGHT_PER_WORKER * 3


def test_a_broken_pool_reports_every_remaining_task(monkeypatch):
    from graphite_features import batch

    monkeypatch.setattr(batch, "ProcessPoolExecutor", _CountingPool)
    _CountingPool.peak, _CountingPool.break_after = 0, 5
    results = {}
    batch._run_local([(i,) for i in range(12)], _slow_square, 2, lambda i, v: results.setdefault(i, v), ())
    assert sorted(results) == list(range(12))  # nothing lost
    failed = [i for i, v in results.items() if isinstance(v, tuple)]
    assert len(failed) == 7 and all("terminated abruptly" in results[i][1] for i in failed)


def test_describe_many_in_process_keeps_order_skips_a_broken_input_and_matches_alone(monkeypatch, tmp_path, clouds,
                                                                                  extractor):
    """The fast twin of the process-pool test: the same bookkeeping with one worker thread
    standing in for the pool (no spawn, no torch import per worker)."""
    from graphite_features import batch

    monkeypatch.setattr(batch, "ProcessPoolExecutor", _CountingPool)
    monkeypatch.setattr(batch, "_single_thread", lambda: None)  # a worker thread must not set this process's threads
    _CountingPool.peak, _CountingPool.break_after = 0, None
    good, broken = clouds
    inputs = [good[0], broken, good[1]]
    with pytest.warns(gf.GraphiteWarning, match=r"broken.ply: .*could not be read.*skipped"):
        items = gf.describe_many(inputs, tmp_path / "out", workers=1, extractor=extractor, progress=False)
    assert [item.input for item in items] == [str(p) for p in inputs]
    assert [item.ok for item in items] == [True, False, True]
    for item, path in ((items[0], good[0]), (items[2], good[1])):
        assert item.output == str(tmp_path / "out" / f"{path.stem}.npz") and item.summary["patches"] == SEEDS
        assert_same_as_alone(item.output, extractor, path)
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["ref.npz", "src.npz"]
    assert _CountingPool.peak >= 1  # the inputs went through the (stand-in) pool


@pytest.mark.slow
def test_cli_registers_the_pairs_of_a_file(capsys, tmp_path, clouds):
    good, broken = clouds
    pairs_file = tmp_path / "pairs.txt"
    # relative paths are relative to the file's folder; comments and blank lines are skipped
    pairs_file.write_text(f"# source target\n{good[0]} {good[1]}\n\n{good[0]} {broken}  # unreadable\n"
                          f"{good[1]} {good[0]}\n")
    output = tmp_path / "out" / "poses.jsonl"
    status = cli.main(["register", "--pairs", str(pairs_file), "-o", str(output), "--workers", "2",
                       "--features", "fpfh", "--num-seeds", "300", "--no-icp", "-q"])
    err = capsys.readouterr().err
    assert status == 1  # one pair failed
    assert err.count("\n") == 1 and "broken.ply" in err and "(skipped)" in err
    lines = [json.loads(line) for line in output.read_text().splitlines()]
    assert [(r["source"], r["target"]) for r in lines] == [(str(good[0]), str(good[1])), (str(good[0]), str(broken)),
                                                           (str(good[1]), str(good[0]))]
    assert set(lines[1]) == {"source", "target", "error", "seconds"}
    for r in (lines[0], lines[2]):
        assert {"transformation", "fitness", "inlier_rmse", "voxel_size", "voxel_size_estimated", "success",
                "seconds"} <= set(r)
        assert r["voxel_size_estimated"] is True and np.array(r["transformation"]).shape == (4, 4)
    alone = gf.register(good[1], good[0], features="fpfh", config=gf.RegistrationConfig(num_seeds=300), icp=False)
    np.testing.assert_allclose(lines[2]["transformation"], np.asarray(alone.transformation), atol=1e-9)


def test_pairs_file_paths_are_relative_to_its_folder_and_bad_lines_are_one_error(capsys, tmp_path, clouds):
    good, _ = clouds
    pairs_file = good[0].parent / "pairs.txt"
    pairs_file.write_text(f"{good[0].name} {good[1].name}\n")
    assert cli.read_pairs_file(pairs_file) == [(str(good[0]), str(good[1]))]
    bad = tmp_path / "bad.txt"
    bad.write_text("a.ply b.ply\nonly_one.ply\n")
    assert cli.main(["register", "--pairs", str(bad)]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "line 2" in err
    assert cli.main(["register", "--pairs", str(tmp_path / "missing.txt")]) == 1
    assert "does not exist" in capsys.readouterr().err
    assert cli.main(["register", str(good[0]), str(good[1]), "--workers", "2"]) == 1
    assert "--pairs" in capsys.readouterr().err
    assert cli.main(["register", str(good[0])]) == 1
    assert "SRC and TGT" in capsys.readouterr().err
