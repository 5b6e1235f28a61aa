"""graphite_features.reconstruct and ``graphite reconstruct``: poses.json, components, the cache, bad input, verification.

Most tests cut overlapping scans out of one real 3DMatch fragment and move each by a known pose,
describe them with FPFH at a coarse voxel and run everything in this process (``workers=1``), so
they take seconds. The registration of real fragments with Graphite is in the slow tests.
"""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
from conftest import data_path, homogeneous, rz
from scipy.spatial.transform import Rotation

import graphite_features as gf
from graphite_features import RegistrationConfig, cli
from graphite_features.errors import GraphiteWarning, InvalidArgumentError
from graphite_features.metrics import relative_pose_errors
from graphite_features.multiway import ReconstructionConfig, tasks
from graphite_features.multiway.graph import GraphEdge, components, solve
from graphite_features.multiway.signatures import candidate_pairs, fit_codebook, joining_pairs, vlad
from graphite_features.multiway.verify import Shape, cycle_filter, rms_motion, weak_joint

VOXEL = 0.05
#: FPFH on 1000 points a scan with a shorter RANSAC: the scans are cut from one fragment and register easily.
FAST = dict(voxel_size=VOXEL, features="fpfh", workers=1, progress=False, registration=RegistrationConfig(num_seeds=1000, max_iteration=20000))


def _pose(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return homogeneous(Rotation.from_rotvec(rng.normal(size=3) * 0.6).as_matrix(), rng.uniform(-1, 1, 3))


@pytest.fixture(scope="module")
def scene():
    """Four overlapping slabs of a real fragment, each moved by a known pose: (clouds, poses mapping each into the fragment)."""
    points = np.load(data_path("scans", "3dmatch_pair", "ref.npy")).astype(np.float64)
    x = points[:, 0]
    lo, hi = np.percentile(x, [2, 98])
    step = (hi - lo) / 5
    clouds, poses = [], []
    for k in range(4):
        part = points[(x >= lo + k * step) & (x < lo + (k + 2) * step)]  # half of each slab is in the next one
        move = _pose(k)
        clouds.append(part @ move[:3, :3].T + move[:3, 3])
        poses.append(np.linalg.inv(move))
    return clouds, poses


@pytest.fixture(scope="module")
def files(scene, tmp_path_factory):
    folder = tmp_path_factory.mktemp("scans")
    paths = []
    for k, c in enumerate(scene[0]):
        paths.append(folder / f"scan_{k}.npy")
        np.save(paths[-1], c.astype(np.float32))
    return paths


@pytest.fixture(scope="module")
def solved(files, tmp_path_factory):
    out = tmp_path_factory.mktemp("out")
    return gf.reconstruct([str(f) for f in files], out_dir=out, **FAST), out


def _right(T, T_gt, deg=5.0, dist=0.1):
    rre, rte = relative_pose_errors(T, T_gt)
    return rre < deg and rte < dist


def test_every_scan_joins_one_component_in_the_first_scans_frame(solved, scene):
    result, _ = solved
    assert result.connected and result.component_count == 1 and result.largest_share == 1.0
    np.testing.assert_allclose(result.poses[0], np.eye(4), atol=1e-9)
    truth = scene[1]
    for a in range(4):
        for b in range(4):
            if a != b:
                assert _right(result.relative_pose(a, b), np.linalg.inv(truth[b]) @ truth[a]), (a, b)


def test_poses_json_has_the_documented_schema(solved, files):
    result, out = solved
    doc = json.loads((out / "poses.json").read_text())
    assert list(doc) == ["scans"] and len(doc["scans"]) == len(files)
    for entry, f, pose in zip(doc["scans"], files, result.poses):
        assert set(entry) == {"path", "pose", "component"}
        assert entry["path"] == str(f) and entry["component"] == 0
        np.testing.assert_allclose(np.array(entry["pose"]), pose)
    report = json.loads((out / "report.json").read_text())
    assert report["pairs_tried"] == len(result.pairs) > 0 and report["connected"] is True
    assert all(p["reasons"] and p["verdict"] for p in report["pairs"])
    assert report["pairs_by_reason"]["sequence"] == 5  # each scan with the next two: (0,1) (0,2) (1,2) (1,3) (2,3)


def test_a_rerun_reads_the_descriptors_and_pairs_from_the_folder(solved, files, monkeypatch):
    _, out = solved

    def boom(*args, **kwargs):
        raise AssertionError("described or registered again")

    monkeypatch.setattr(tasks, "describe_scan", boom)
    monkeypatch.setattr(tasks, "register_pair", boom)
    again = gf.reconstruct([str(f) for f in files], out_dir=out, **FAST)
    assert again.described == 0 and again.registered == 0 and again.connected


def test_ctrl_c_keeps_what_was_computed_and_a_rerun_continues(files, tmp_path, monkeypatch):
    real = tasks.register_pair
    done = []

    def interrupted(*args):
        if len(done) == 2:
            raise KeyboardInterrupt
        done.append(args)
        return real(*args)

    monkeypatch.setattr(tasks, "register_pair", interrupted)
    with pytest.raises(KeyboardInterrupt):
        gf.reconstruct([str(f) for f in files], out_dir=tmp_path, **FAST)
    calls = []
    monkeypatch.setattr(tasks, "register_pair", lambda *a: calls.append(a) or real(*a))
    again = gf.reconstruct([str(f) for f in files], out_dir=tmp_path, **FAST)
    assert again.described == 0 and again.connected  # every scan was described before the interrupt
    assert again.registered == len(calls) > 0 and not {a[1:] for a in calls} & {a[1:] for a in done}


def test_a_changed_setting_describes_afresh(solved, files, monkeypatch):
    _, out = solved
    calls = []
    real = tasks.describe_scan
    monkeypatch.setattr(tasks, "describe_scan", lambda *a: calls.append(a) or real(*a))
    gf.reconstruct([str(f) for f in files[:2]], out_dir=out, seed=1, **FAST)
    assert len(calls) == 2


def test_clouds_in_memory_and_no_folder(scene):
    result = gf.reconstruct(scene[0][:3], **FAST)
    assert result.scans == [None, None, None] and result.out_dir is None and result.connected
    with pytest.warns(GraphiteWarning, match=r"clouds\[1\].*NaN.*left out"):
        result = gf.reconstruct([scene[0][0], np.full((50, 3), np.nan), scene[0][1]], **FAST)
    assert result.poses[1] is None and result.components[0] == result.components[2] == 0


def test_a_failing_scan_is_named_and_left_out(files, tmp_path):
    broken = tmp_path / "broken.ply"
    broken.write_bytes(b"")
    scans = [str(files[0]), str(broken), str(files[1]), str(files[2])]
    with pytest.warns(GraphiteWarning, match=r"broken\.ply.*left out"):
        result = gf.reconstruct(scans, out_dir=tmp_path / "out", **FAST)
    assert result.poses[1] is None and result.components[1] is None and 1 in result.errors
    assert not result.connected and result.component_count == 1 and result.component_sizes == [3]
    doc = json.loads((tmp_path / "out" / "poses.json").read_text())
    assert doc["scans"][1] == {"path": str(broken), "pose": None, "component": None}


def test_fewer_than_two_readable_scans_is_a_clear_error(files, tmp_path):
    with pytest.raises(InvalidArgumentError, match="at least 2 scans"):
        gf.reconstruct([str(files[0])], **FAST)
    with pytest.warns(GraphiteWarning), pytest.raises(InvalidArgumentError, match="at least 2 scans that can be read.*missing"):
        gf.reconstruct([str(files[0]), str(tmp_path / "missing.ply")], **FAST)


def test_scans_in_different_units_are_refused(scene):
    mm = [scene[0][0], scene[0][1] * 1000.0, scene[0][2]]
    with pytest.raises(InvalidArgumentError, match="different units"):
        gf.reconstruct(mm, **FAST)


def test_scans_that_share_nothing_are_each_their_own_component():
    rng = np.random.default_rng(0)
    blobs = [rng.normal(size=(600, 3)) * [2.0, 2.0, 0.05] + k * 50 for k in range(3)]  # flat noise: nothing to match
    with pytest.warns(GraphiteWarning, match="no pair of the 3 scans could be verified"):
        result = gf.reconstruct(blobs, **FAST)
    assert result.components == [0, 1, 2] and not result.connected and result.component_sizes == [1, 1, 1]
    assert all(np.allclose(P, np.eye(4)) for P in result.poses)


def test_bad_options_are_refused(files):
    with pytest.raises(InvalidArgumentError, match="list of scans"):
        gf.reconstruct(str(files[0]))
    with pytest.raises(InvalidArgumentError, match="viewpoint"):
        gf.reconstruct([str(f) for f in files], viewpoint=[(0, 0, 0)], **FAST)
    with pytest.raises(InvalidArgumentError, match="features"):
        gf.reconstruct([str(f) for f in files], voxel_size=VOXEL, features="sift")
    with pytest.raises(InvalidArgumentError, match="top_k"):
        ReconstructionConfig(top_k=0)


# --------------------------------------------------------------------------- the parts

def _shape(seed=0):
    pts = np.random.default_rng(seed).normal(size=(500, 3)) * [2.0, 1.0, 0.5] + [1.0, 0.0, 3.0]
    return pts, Shape(pts.mean(0), np.cov(pts.T, bias=True))


def test_rms_motion_is_the_rms_distance_the_points_move():
    pts, shape = _shape()
    T = homogeneous(rz(7.0), [0.1, -0.2, 0.3])
    moved = pts @ T[:3, :3].T + T[:3, 3]
    assert rms_motion(T, shape) == pytest.approx(np.sqrt(((moved - pts) ** 2).sum(1).mean()))


def test_the_cycle_check_removes_a_planted_wrong_edge():
    """Five scans, every pair an edge with its true pose but one turned by 180 degrees about the vertical."""
    shapes = {k: _shape(k)[1] for k in range(5)}
    world = {k: _pose(10 + k) for k in range(5)}
    poses = {(a, b): np.linalg.inv(world[b]) @ world[a] for a in range(5) for b in range(a + 1, 5)}
    flip = homogeneous(rz(180.0), [0.2, 0.0, 0.0])
    poses[1, 3] = flip @ poses[1, 3]
    support = {e: 50 for e in poses}
    support[1, 3] = 80  # confident, as wrong poses are
    verdict = cycle_filter(poses, shapes, 0.15, support)
    assert list(verdict.removed) == [(1, 3)]
    assert all(n > 0 for n in verdict.kept.values())


def test_a_group_hung_on_one_scan_is_kept_apart_unless_strongly_joined():
    group_a, group_b = [0, 1, 2], [3, 4, 5]
    edges = {(0, 1): 90, (1, 2): 90, (0, 2): 90, (3, 4): 90, (4, 5): 90, (3, 5): 90, (1, 3): 20, (2, 3): 15}  # both via scan 3
    left, right = weak_joint(range(6), edges, 60)
    assert {frozenset(left), frozenset(right)} == {frozenset(group_a), frozenset(group_b)}
    assert weak_joint(range(6), {**edges, (1, 3): 50}, 60) is None  # 65 matches across
    assert weak_joint(range(6), {**edges, (2, 4): 15}, 60) is None  # two scans on each side
    assert weak_joint(range(6), edges, 60, clear={(1, 3)}) is None  # a clear winner among them


def test_candidate_pairs_say_why_and_join_components():
    sig = np.eye(6)
    sig[5] = sig[0] * 0.9 + sig[5] * 0.1  # scan 5 looks like scan 0
    sig /= np.linalg.norm(sig, axis=1, keepdims=True)
    sim = sig @ sig.T
    pairs = {(c.i, c.j): c.reasons for c in candidate_pairs(sim, 1, 1)}
    assert pairs[0, 1] == ["sequence"] or "sequence" in pairs[0, 1]
    assert "similar" in pairs[0, 5]
    assert len(pairs) < 15
    joins = joining_pairs(sim, {0: 0, 1: 0, 2: 0, 3: 1, 4: 1, 5: 1}, {(0, 1)}, 1)
    assert all(c.reasons == ["joining"] for c in joins) and (0, 5) in {(c.i, c.j) for c in joins}


def test_signatures_of_the_same_descriptors_agree_and_differ_from_others():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(300, 8)), rng.normal(size=(300, 8)) + 3
    codebook = fit_codebook(np.concatenate([rng.normal(size=(100, 8)), rng.normal(size=(100, 8)) + 3]), 4)
    va, va2, vb = vlad(a, codebook), vlad(a[::-1], codebook), vlad(b, codebook)  # the same descriptors in another order
    assert va @ va2 == pytest.approx(1.0, abs=1e-5) and va @ vb < 0.9
    assert np.linalg.norm(va) == pytest.approx(1.0, abs=1e-5)


def test_components_are_numbered_by_size():
    assert components(range(6), [(4, 5), (0, 2), (2, 3)]) == {0: 0, 2: 0, 3: 0, 4: 1, 5: 1, 1: 2}


def test_solve_keeps_the_first_scan_fixed_and_drops_a_disagreeing_edge():
    shapes = {k: _shape(k)[1] for k in range(4)}
    world = {k: _pose(20 + k) for k in range(4)}
    info = np.eye(6) * 1000
    edges = [GraphEdge(a, b, np.linalg.inv(world[b]) @ world[a], info, 50) for a, b in ((0, 1), (1, 2), (2, 3), (0, 2), (1, 3))]
    edges.append(GraphEdge(0, 3, homogeneous(rz(90.0)) @ np.linalg.inv(world[3]) @ world[0], info, 5))
    sol = solve(range(4), edges, shapes, 0.05, residual_voxels=6, information_voxels=1.5, edge_prune_threshold=0.25,
                preference_loop_closure=1.0)
    np.testing.assert_allclose(sol.poses[0], np.eye(4), atol=1e-9)
    assert (0, 3) in sol.dropped and len(sol.edges) == 5
    for k in range(4):
        assert _right(sol.poses[k], np.linalg.inv(world[0]) @ world[k], 1.0, 0.01)


# --------------------------------------------------------------------------- the command

@pytest.mark.slow
def test_the_command_writes_poses_and_says_whether_the_scans_joined(files, tmp_path, capsys):
    out = tmp_path / "out"
    args = ["reconstruct", *map(str, files), "-o", str(out), "--voxel-size", str(VOXEL), "--features", "fpfh", "--workers", "1", "-q"]
    assert cli.main(args) == 0
    assert json.loads((out / "poses.json").read_text())["scans"][0]["component"] == 0
    assert json.loads((out / "run.json").read_text())["scans"] == [str(f) for f in files]
    assert cli.main(["reconstruct", "-o", str(out), "--resume", "--workers", "1", "-q"]) == 0  # scans and options from run.json
    assert cli.main(["reconstruct", "-o", str(out), "--resume", "--voxel-size", "0.1", "-q"]) == 1
    assert "differs from the run's" in capsys.readouterr().err
    assert cli.main(["reconstruct", "-o", str(tmp_path / "none"), "--resume", "-q"]) == 1
    assert "no run to resume" in capsys.readouterr().err
    broken = tmp_path / "broken.ply"
    broken.write_bytes(b"")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GraphiteWarning)
        code = cli.main(["reconstruct", *map(str, files), str(broken), "-o", str(tmp_path / "o2"), "--voxel-size", str(VOXEL),
                         "--features", "fpfh", "--workers", "1", "-q"])
    assert code == cli.EXIT_NOT_SUCCESSFUL
    assert "1 scan(s) left out" in capsys.readouterr().err


# --------------------------------------------------------------------------- real fragments, Graphite

@pytest.mark.slow
def test_real_fragments_with_graphite_and_the_map(tmp_path):
    """Six consecutive hotel fragments at 2.5 cm with the default model: one component, the listed pairs right, a map."""
    from graphite_bench.reconstruction import pair_lists, scene_files, score

    files = scene_files(data_path(), "3dmatch_hotel_umd1")[:6]
    result = gf.reconstruct([str(f) for f in files], 0.025, viewpoint=(0, 0, 0), out_dir=tmp_path, workers=1, write_map=True,
                            progress=False)
    assert result.connected
    listed = pair_lists(data_path(), "3dmatch_hotel_umd1", 6)["3DMatch"]
    assert score(result.poses, result.components, listed)["right"] == 1.0
    assert (tmp_path / "map.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and (tmp_path / "map.ply").stat().st_size > 1000


@pytest.mark.slow
def test_a_dask_cluster_and_a_process_pool_give_the_serial_result(files, solved, tmp_path):
    """The same scans on two worker processes and on a two-worker Dask cluster: the poses of the in-process run."""
    distributed = pytest.importorskip("dask.distributed")
    serial, _ = solved
    pooled = gf.reconstruct([str(f) for f in files], out_dir=tmp_path / "pool", **{**FAST, "workers": 2})
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        on_dask = gf.reconstruct([str(f) for f in files], out_dir=tmp_path / "dask", client=cluster.scheduler_address,
                                 **{k: v for k, v in FAST.items() if k != "workers"})
    for result in (pooled, on_dask):
        assert result.connected and result.registered == len(serial.pairs)
        for a, b in zip(result.poses, serial.poses):
            np.testing.assert_allclose(a, b, atol=1e-6)
