"""graphite adapt: views, pseudo-poses, the loss, the loop's exact resume, the label-free check, the command, and that it reads no labels."""

from __future__ import annotations

import copy
import json
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import data_path
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

import graphite_features as gf
from graphite_features import cli
from graphite_features.adapt import AdaptConfig, adapt, checkpoint_path
from graphite_features.adapt import run as run_module
from graphite_features.adapt.check import CheckFigures, figures, holdout_split, improved, reference_poses
from graphite_features.adapt.loop import LoopConfig, Optimiser, draw_batch, run_steps
from graphite_features.adapt.losses import descriptor_distillation, descriptor_triplet, not_negative_mask
from graphite_features.adapt.pairs import Cloud, PairSet
from graphite_features.adapt.pseudo import Described, PairPose, PoseConfig, PoseGraph, confirm_cycles
from graphite_features.adapt.views import ViewConfig, make_view, view_pairs
from graphite_features.bundled import model_path
from graphite_features.errors import InvalidArgumentError, InvalidPointCloudError, WeightsError
from graphite_features.io.conversion import PointSet, estimate_normals
from graphite_features.network import GraphConfig
from graphite_features.weights import _read_checked, load_weights, parse_card

#: Small counts so a whole adaptation takes seconds: few patches, few seeds, a few steps.
TINY = dict(view_patches=16, pose_patches=16, min_steps=1, poses=PoseConfig(seeds_per_scan=96, candidates_per_scan=3, min_inliers=4),
            loop=LoopConfig(batch_size=16, output_patches=8))


def _room(rng: np.random.Generator, spacing: float = 0.05) -> np.ndarray:
    """Points on a floor, two walls and a few boxes (metres): a 4 m x 3 m corner of a room."""
    def plane(origin, u, v, lu, lv):
        a, b = np.meshgrid(np.arange(0, lu, spacing), np.arange(0, lv, spacing))
        return np.asarray(origin) + a.reshape(-1, 1) * np.asarray(u) + b.reshape(-1, 1) * np.asarray(v)

    parts = [plane([0, 0, 0], [1, 0, 0], [0, 1, 0], 4, 3), plane([0, 0, 0], [1, 0, 0], [0, 0, 1], 4, 2),
             plane([0, 0, 0], [0, 1, 0], [0, 0, 1], 3, 2)]
    for _ in range(5):
        c = rng.uniform([0.4, 0.4, 0], [3.4, 2.4, 0])
        s = rng.uniform(0.2, 0.6, 3)
        parts += [plane(c + [0, 0, s[2]], [1, 0, 0], [0, 1, 0], s[0], s[1]), plane(c, [1, 0, 0], [0, 0, 1], s[0], s[2]),
                  plane(c, [0, 1, 0], [0, 0, 1], s[1], s[2])]
    return np.concatenate(parts) + rng.normal(0, 0.003, (sum(len(p) for p in parts), 3))


def toy_scans(count: int = 6, seed: int = 0) -> list[PointSet]:
    """``count`` overlapping views of one toy room, each in its own sensor's frame (sensor at the origin)."""
    rng = np.random.default_rng(seed)
    room = _room(rng)
    scans = []
    for k in range(count):
        centre = np.array([0.8 + 2.4 * k / max(count - 1, 1), 1.5, 1.0])
        keep = np.linalg.norm(room[:, :2] - centre[:2], axis=1) < 1.4
        sensor = centre + [0.0, 1.2, 0.6]
        R = Rotation.random(random_state=rng).as_matrix()
        local = (room[keep] - sensor) @ R.T  # the scan in a frame whose origin is the sensor
        scans.append(PointSet(local, None, np.zeros(3)))
    return scans


def _cloud(points: np.ndarray, sensor=None) -> Cloud:
    return Cloud(points, estimate_normals(points, radius=0.1, max_nn=30), None if sensor is None else np.asarray(sensor, float))


# -- losses ---------------------------------------------------------------------------------------------------------


def test_not_negative_mask_blocks_near_positives_and_unknown_groups():
    group = np.array([0, 0, 0, 1])
    world = np.array([[0, 0, 0], [0.1, 0, 0], [5, 0, 0], [0, 0, 0]], dtype=float)
    radius = np.full(4, 0.4)
    rooms = not_negative_mask(group, world, radius, 1.5, other_groups=True)
    scans = not_negative_mask(group, world, radius, 1.5, other_groups=False)
    assert rooms[0, 1] and not rooms[0, 2] and not rooms[0, 3]  # another room is a true negative
    assert scans[0, 1] and not scans[0, 2] and scans[0, 3]  # another unregistered scan may show the same place
    assert rooms.diagonal().all() and scans.diagonal().all()


def test_descriptor_triplet_prefers_matching_descriptors_and_distillation_is_zero_at_the_teacher():
    rng = np.random.default_rng(0)
    a = torch.nn.functional.normalize(torch.from_numpy(rng.normal(size=(8, 32)).astype(np.float32)), dim=1)
    noise = torch.nn.functional.normalize(torch.from_numpy(rng.normal(size=(8, 32)).astype(np.float32)), dim=1)
    eye = torch.eye(8, dtype=torch.bool)
    near = torch.nn.functional.normalize(a + 0.05 * noise, dim=1)
    assert descriptor_triplet(a, near, eye) < 0.2 < descriptor_triplet(a, noise, eye)
    assert float(descriptor_distillation(a, a)) == 0.0 and float(descriptor_distillation(a, noise)) > 0.5


def test_the_trainer_uses_the_sdk_losses_and_checkpoints():
    from graphite_features.adapt import loop, losses, pairs
    from graphite_train import losses as train_losses
    from graphite_train import patch_data, trainer
    from graphite_train.scenes import stage

    assert train_losses.descriptor_triplet is losses.descriptor_triplet and train_losses.ratio_triplet is losses.ratio_triplet
    assert stage.not_negative_mask is losses.not_negative_mask
    assert patch_data.cut_patches is pairs.cut_patches and trainer.cosine_schedule is loop.cosine_schedule


# -- views ----------------------------------------------------------------------------------------------------------


def test_a_view_is_a_partial_resampled_noisy_copy_seen_from_a_moved_sensor():
    rng = np.random.default_rng(1)
    scan = _cloud(toy_scans(1)[0].points, sensor=np.zeros(3))
    view = make_view(scan, 0.05, rng, ViewConfig(keep=(0.6, 0.6), noise=(0.2, 0.2)))
    assert 0.3 * len(scan.points) < len(view.clean) < 0.8 * len(scan.points)
    # noise-free points map back onto the scan's surface (within a voxel), the noisy ones are in another frame
    dist, _ = cKDTree(scan.points).query(view.clean)
    assert np.median(dist) < 0.05
    assert np.allclose(np.linalg.norm(view.cloud.normals, axis=1), 1.0)
    assert not np.allclose(view.cloud.sensor, 0.0)  # the sensor moved into the view's frame


def test_view_pairs_are_the_same_surface_point_in_two_views():
    rng = np.random.default_rng(2)
    scan = _cloud(toy_scans(1)[0].points, sensor=np.zeros(3))
    pairs = view_pairs(scan, 0.05, rng, count=20, radius=0.4, patch_size=32, graph=GraphConfig(frame="toldi", sampling="spread"),
                       group=3)
    assert len(pairs) == 20 and pairs.anchor_feats.shape == (20, 32, 6) and (pairs.group == 3).all()
    assert pairs.anchor_mask[:, 0].all() and pairs.pos_mask[:, 0].all()
    # the anchors' positions are points of the scan (in its own frame, the group's)
    dist, _ = cKDTree(scan.points).query(pairs.world)
    assert dist.max() < 0.05


# -- pseudo-poses -----------------------------------------------------------------------------------------------------


def _pose(rng, t=1.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    T[:3, 3] = rng.uniform(-t, t, 3)
    return T


def test_a_triangle_of_registrations_confirms_its_pairs_and_a_wrong_pose_breaks_it():
    rng = np.random.default_rng(3)
    absolute = [_pose(rng) for _ in range(4)]
    clouds = [_cloud(rng.uniform(-1, 1, (200, 3))) for _ in range(4)]
    graph = PoseGraph(4)
    for i, j in ((0, 1), (0, 2), (1, 2), (2, 3)):
        graph.poses[i, j] = PairPose(i, j, np.linalg.inv(absolute[i]) @ absolute[j], 30, 100, 0.5)
    cfg = PoseConfig()
    assert confirm_cycles(graph, clouds, 0.025, cfg) == {(0, 1), (0, 2), (1, 2)}  # (2, 3) closes no triangle
    wrong = graph.poses[1, 2].transformation @ _pose(rng, 0.5)
    graph.poses[1, 2] = PairPose(1, 2, wrong, 30, 100, 0.5)
    assert confirm_cycles(graph, clouds, 0.025, cfg) == set()
    # frames: a group's poses compose the confirmed ones
    graph.poses[1, 2] = PairPose(1, 2, np.linalg.inv(absolute[1]) @ absolute[2], 30, 100, 0.5)
    graph.confirmed = confirm_cycles(graph, clouds, 0.025, cfg)
    group, to_group = graph.frames()
    assert group[0] == group[1] == group[2] != group[3]
    root = group[0]
    for s in (0, 1, 2):
        np.testing.assert_allclose(to_group[s], np.linalg.inv(absolute[root]) @ absolute[s], atol=1e-9)
    assert PoseGraph.from_state(json.loads(json.dumps(graph.to_state()))).confirmed == graph.confirmed


# -- the label-free check -------------------------------------------------------------------------------------------------


def test_holdout_split_is_seeded_and_leaves_enough_to_train_on():
    a, b = holdout_split(60, 0.2, 0), holdout_split(60, 0.2, 0)
    assert len(a) == 12 and (a == b).all() and not (a == holdout_split(60, 0.2, 1)).all()
    assert len(holdout_split(5, 0.1, 0)) == 1
    with pytest.raises(InvalidArgumentError, match="leave 2 to train on"):
        holdout_split(4, 0.5, 0)
    with pytest.raises(InvalidArgumentError, match="holdout"):
        holdout_split(10, 0.0, 0)


def test_check_figures_count_inliers_under_the_reference_pose():
    rng = np.random.default_rng(4)
    points = rng.uniform(-1, 1, (300, 3))
    T = _pose(rng)
    clouds = [Cloud(points @ T[:3, :3].T + T[:3, 3], None, None), Cloud(points.copy(), None, None)]  # scan 1 mapped by T is scan 0
    desc = torch.nn.functional.normalize(torch.from_numpy(rng.normal(size=(300, 32)).astype(np.float32)), dim=1).numpy()
    idx = np.arange(300)
    good = Described([desc, desc], [idx, idx])
    half = desc.copy()
    half[:150] = half[150:300][::-1]  # half the descriptors now point at other points
    bad = Described([desc, half], [idx, idx])
    graph = PoseGraph(2, {(0, 1): PairPose(0, 1, T, 50, 300, 0.9)}, {(0, 1)})
    refs = reference_poses([graph], [1], clouds, 0.025)
    assert set(refs) == {(0, 1)}
    after, before = figures(graph, good, clouds, refs, [1], 0.025), figures(graph, bad, clouds, refs, [1], 0.025)
    assert after.inlier_ratio == 1.0 and after.match_recall == 1.0 and after.confirmed == 1
    assert before.inlier_ratio < 1.0 and improved(before, after) and not improved(after, before)
    assert not improved(before, CheckFigures(1, 0, 0.0, 0.0))


# -- the loop: exact resume ---------------------------------------------------------------------------------------------


def _pool(rng, count=40, width=16) -> PairSet:
    feats = rng.normal(0, 0.3, (count, width, 6)).astype(np.float32)
    mask = np.ones((count, width), dtype=bool)
    return PairSet(feats, mask, (feats + rng.normal(0, 0.05, feats.shape)).astype(np.float32), mask.copy(),
                   np.repeat([0, 1], count // 2), rng.uniform(0, 5, (count, 3)), np.full(count, 0.4))


def test_run_steps_resumed_from_its_state_ends_with_the_uninterrupted_weights():
    rng = np.random.default_rng(5)
    pools = [_pool(rng)]
    model, _ = load_weights("graphite-objects")
    teacher, _ = load_weights("graphite-objects")
    cfg = LoopConfig(batch_size=8, distill_weight=0.5, output_patches=4)
    straight = copy.deepcopy(model)
    opt = Optimiser.create(straight, cfg, 6)
    run_steps(straight, teacher, pools, opt, config=cfg, seed=1, start=0, stop=6)
    first = copy.deepcopy(model)
    opt1 = Optimiser.create(first, cfg, 6)
    running = run_steps(first, teacher, pools, opt1, config=cfg, seed=1, start=0, stop=3)
    state = {"model": first.state_dict(), **opt1.state()}
    resumed = copy.deepcopy(model)
    resumed.load_state_dict(state["model"])
    run_steps(resumed, teacher, pools, Optimiser.create(resumed, cfg, 6, state), config=cfg, seed=1, start=3, stop=6, running=running)
    for k, v in straight.state_dict().items():
        torch.testing.assert_close(resumed.state_dict()[k], v, rtol=0, atol=0)
    assert any(not torch.equal(v, model.state_dict()[k]) for k, v in straight.state_dict().items())  # it trained


def test_a_batch_draws_from_every_pool_and_few_groups():
    rng = np.random.default_rng(6)
    a, b = _pool(rng), _pool(rng)
    b.group = np.arange(len(b)) % 5 + 10
    batch = draw_batch([a, b], 16, 2, np.random.default_rng(0))
    assert len(batch) == 16 and len(set(batch.group) & {0, 1}) >= 1 and len(set(batch.group) - {0, 1}) == 2


# -- the whole run --------------------------------------------------------------------------------------------------------


def test_adapt_writes_a_packaged_model_that_the_sdk_uses_by_path(tmp_path):
    scans = toy_scans(6)
    out = tmp_path / "adapted.pt"
    t0 = time.perf_counter()
    # steps below min_steps: the steps asked for (min_steps only bounds the budget's trimming)
    result = adapt(scans, out, weights="graphite-objects", voxel_size=0.05, steps=3, keep_adapted=True, progress=False, num_threads=1,
                   command="graphite adapt toy", **{**TINY, "min_steps": 5})
    wall = time.perf_counter() - t0
    stages = sum(v for k, v in result.seconds.items() if k != "total")
    assert stages <= result.seconds["total"] <= wall + 0.1  # the run's time, each stage counted once
    assert result.adapted and result.steps == 3 and result.scans == 6 and result.heldout == 1
    assert not checkpoint_path(out).exists()
    model, meta = load_weights(out)
    start, start_meta = load_weights("graphite-objects")
    assert meta["inference"] == start_meta["inference"] and model.graph_config == start.graph_config
    fields = parse_card(meta["card"])
    assert fields["name"] == "graphite-objects-adapted" and fields["recipe"] == "graphite adapt toy"
    assert "label-free check on 1 held-out scans" in fields["headline"] and meta["adapt"]["steps"] == 3
    ext = gf.GraphiteExtractor(weights=str(out), num_seeds=20)
    assert ext.model_name == "graphite-objects-adapted" and ext.settings == gf.GraphiteExtractor(weights="graphite-objects").settings
    assert ext.compute(scans[0]).descriptors.shape == (20, 32)
    assert any(not torch.equal(v, start.state_dict()[k]) for k, v in model.state_dict().items())
    assert np.array_equal(scans[0].viewpoint, np.zeros(3))  # the caller's clouds are untouched


@pytest.mark.slow
def test_a_run_stopped_by_ctrl_c_resumes_to_the_uninterrupted_weights(tmp_path, monkeypatch):
    scans = toy_scans(5, seed=1)
    options = dict(weights="graphite-objects", voxel_size=0.05, steps=6, signals=("views",), keep_adapted=True, progress=False,
                   num_threads=1, **TINY)
    adapt(scans, tmp_path / "straight.pt", **options)
    real = run_module.run_steps

    def stop_at_step_3(*args, on_step=None, **kw):
        def interrupting(done, running):
            on_step(done, running)
            if done == 3:
                raise KeyboardInterrupt
        return real(*args, on_step=interrupting, **kw)

    monkeypatch.setattr(run_module, "run_steps", stop_at_step_3)
    out = tmp_path / "resumed.pt"
    with pytest.raises(KeyboardInterrupt):
        adapt(scans, out, **options)
    assert checkpoint_path(out).is_file() and not out.exists()
    monkeypatch.setattr(run_module, "run_steps", real)
    with pytest.raises(InvalidArgumentError, match="other scans, weights, options or seed"):
        adapt(scans, out, **{**options, "seed": 1}, resume=True)
    adapt(scans, out, **options, resume=True)
    a, _ = load_weights(tmp_path / "straight.pt")
    b, _ = load_weights(out)
    for k, v in a.state_dict().items():
        torch.testing.assert_close(b.state_dict()[k], v, rtol=0, atol=0)


def test_without_improvement_the_starting_weights_are_written(tmp_path, monkeypatch):
    monkeypatch.setattr(run_module, "improved", lambda before, after: False)
    # a step slower than the whole budget: the plan trims the two steps asked for to min_steps,
    # whatever the machine's real speed
    monkeypatch.setattr(run_module, "seconds_per_step", lambda *a, **k: 1000.0)
    out = tmp_path / "a.pt"
    result = adapt(toy_scans(5, seed=2), out, weights="graphite-objects", voxel_size=0.05, minutes=0.01, steps=2,
                   signals=("views",), progress=False, num_threads=1, **TINY)
    assert not result.adapted and not result.improved and result.steps == 1
    model, meta = load_weights(out)
    start, _ = load_weights("graphite-objects")
    for k, v in start.state_dict().items():
        assert torch.equal(model.state_dict()[k], v)
    assert "the starting network unchanged" in parse_card(meta["card"])["headline"]


@pytest.mark.parametrize("scans, options, error", [
    (lambda p: toy_scans(4), {}, "at least 5 scans"),
    (lambda p: [str(p / "missing.npy")] * 1 + toy_scans(5), {}, "does not exist"),
    (lambda p: toy_scans(5)[:4] + [np.full((50, 3), np.nan)], {}, "NaN"),
    (lambda p: toy_scans(5)[:4] + [np.random.default_rng(0).random((5, 3))], {}, "scan 4 must have at least 16 points"),
    (lambda p: toy_scans(5), {"voxel_size": 1e-5}, "mm vs m"),
    (lambda p: toy_scans(5), {"signals": ("distill",)}, "views or poses"),
])
def test_bad_input_gets_a_short_error_before_any_work(tmp_path, scans, options, error):
    with pytest.raises((InvalidArgumentError, InvalidPointCloudError), match=error):
        adapt(scans(tmp_path), tmp_path / "a.pt", progress=False, **options)
    assert not (tmp_path / "a.pt").exists()


def test_the_command_reports_errors_in_one_line(tmp_path, capsys):
    (tmp_path / "d").mkdir()
    files = []
    for k, s in enumerate(toy_scans(5)):
        np.save(tmp_path / f"s{k}.npy", s.points)
        files.append(str(tmp_path / f"s{k}.npy"))
    assert cli.main(["adapt", *files[:3], "-o", str(tmp_path / "a.pt")]) == 1
    assert "at least 5 scans" in capsys.readouterr().err
    assert cli.main(["adapt", *files, "-o", str(tmp_path / "d")]) == 1
    assert "is a folder" in capsys.readouterr().err
    assert cli.main(["adapt", *files, "-o", str(tmp_path / "a.pt"), "--signals", "nonsense"]) == 2
    with pytest.raises(WeightsError):
        adapt(files, tmp_path / "a.pt", weights=str(tmp_path / "none.pt"), progress=False)


def test_the_command_adapts_and_the_result_registers_by_path(tmp_path, capsys, monkeypatch):
    files = []
    for k, s in enumerate(toy_scans(6)):
        np.save(tmp_path / f"s{k}.npy", s.points)
        files.append(str(tmp_path / f"s{k}.npy"))
    import graphite_features.adapt as adapt_package

    monkeypatch.setattr(adapt_package, "adapt", lambda *a, **kw: adapt(*a, config=AdaptConfig(**TINY), **kw))
    out = tmp_path / "adapted.pt"
    code = cli.main(["adapt", *files, "-o", str(out), "--weights", "graphite-objects", "--voxel-size", "0.05", "--viewpoint", "0", "0", "0",
                     "--steps", "2", "--keep-adapted", "--threads", "1"])
    text = capsys.readouterr()
    assert code == 0 and "label-free check on 1 held-out scans" in text.out and out.is_file()
    _, meta = load_weights(out)
    assert meta["adapt"]["command"].startswith("graphite adapt ") and "--steps 2" in meta["adapt"]["command"]
    result = gf.register(np.load(files[0]), np.load(files[1]), voxel_size=0.05, features=str(out), viewpoint=(0, 0, 0))
    assert np.asarray(result.transformation).shape == (4, 4)
    assert cli.main(["models", str(out)]) == 0 and "graphite-objects-adapted" in capsys.readouterr().out


def test_adapting_benchmark_fragments_reads_only_the_given_clouds_and_the_weights(tmp_path):
    """No gt.log, pair list or other file: an audit hook records every file opened while adapting."""
    scene = data_path("scans", "3dmatch_redkitchen")
    files = [str(scene / f"cloud_bin_{k}.npy") for k in range(5)]
    weights = str(model_path("graphite-scans"))
    out = tmp_path / "adapted.pt"
    opened: list[str] = []
    recording = [False]

    def hook(event, args):
        if recording[0] and event == "open" and isinstance(args[0], (str, bytes, Path)):
            opened.append(str(Path(args[0] if not isinstance(args[0], bytes) else args[0].decode()).resolve()))

    sys.addaudithook(hook)
    _read_checked.cache_clear()  # weights read earlier in this process are not read again
    recording[0] = True
    try:
        adapt(files, out, voxel_size=0.025, viewpoint=(0, 0, 0), steps=1, keep_adapted=True, progress=False, num_threads=1, **TINY)
    finally:
        recording[0] = False
    allowed = {str(Path(f).resolve()) for f in files} | {str(Path(weights).resolve())}
    written = {str(p.resolve()) for p in (out, checkpoint_path(out))}
    code = tuple(str(Path(p).resolve()) for p in {sys.prefix, sys.base_prefix, sys.exec_prefix})
    data_files = [p for p in opened if p not in allowed and not p.startswith(code) and not p.startswith(("/proc", "/sys", "/dev"))
                  and not any(p.startswith(w) for w in written)]
    assert not data_files, f"adapt opened files besides the clouds and the weights: {data_files}"
    assert not [p for p in opened if p.endswith(".log")]
    assert set(allowed) <= set(opened)  # it did read the clouds (the hook works)
    recording[0] = True
    try:
        (scene / "3DMatch" / "gt.log").read_text()  # the control: a read of the pair list is seen
    finally:
        recording[0] = False
    assert str((scene / "3DMatch" / "gt.log").resolve()) in opened


def test_a_kept_starting_pass_is_shared_by_runs_on_the_same_scans(tmp_path, monkeypatch):
    scans = toy_scans(5, seed=3)
    options = dict(weights="graphite-objects", voxel_size=0.05, steps=1, signals=("views",), keep_adapted=True, progress=False,
                   num_threads=1, pass_cache=tmp_path / "passes", **TINY)
    real, calls = run_module.registration_pass, []

    def counted(*args, **kw):
        calls.append(1)
        return real(*args, **kw)

    monkeypatch.setattr(run_module, "registration_pass", counted)
    first = adapt(scans, tmp_path / "a.pt", **options)
    assert len(calls) == 2 and len(list((tmp_path / "passes").glob("pass-*.pt"))) == 1  # the starting pass and the final one
    second = adapt(scans, tmp_path / "b.pt", **{**options, "signals": ("views", "distill")})
    assert len(calls) == 3  # only the final pass ran again
    assert second.registrations["base"].confirmed == first.registrations["base"].confirmed
    a, b = first.registrations["base"].poses, second.registrations["base"].poses
    assert a.keys() == b.keys() and all(np.array_equal(a[k].transformation, b[k].transformation) for k in a)


def test_with_nothing_confirmed_poses_alone_train_nothing_and_write_the_start(tmp_path):
    strict = dict(TINY, poses=PoseConfig(seeds_per_scan=96, candidates_per_scan=3, min_inliers=10_000))
    result = adapt(toy_scans(5, seed=4), tmp_path / "a.pt", weights="graphite-objects", voxel_size=0.05, steps=3, signals=("poses",),
                   progress=False, num_threads=1, **strict)
    assert result.steps == 0 and not result.adapted and result.training_pairs == {"poses": 0}
    assert result.confirmed == {"base": 0, "final": 0}
