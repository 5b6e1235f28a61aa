"""The outdoor training set: configuration, determinism, the cache, the ScanPatchSet layout, training on it, the recipe, the realism check."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from conftest import data_path

from graphite_features.errors import InvalidArgumentError
from graphite_features.network import GraphConfig, GraphiteNet
from graphite_train.outdoor import OutdoorDataConfig, build_outdoor_set, dataset, load_or_build_outdoor_set
from graphite_train.outdoor.compare import eth_scene, format_table, planarity, scan_statistics
from graphite_train.scenes import ScanPatchSet, ScanStage

#: One park, scanned four times by the tilting scanner (about 5 s of CPU).
TINY = OutdoorDataConfig.tiny(num_scenes=1, scene_kinds=("park",), scanners=(("tilting", 1.0, 0.3, 0.5),))


@pytest.fixture(scope="module")
def tiny_set(tmp_path_factory):
    cache = tmp_path_factory.mktemp("outdoor-cache")
    return cache, load_or_build_outdoor_set(TINY, 0, cache)


def test_config_refuses_bad_settings():
    for bad in (dict(scene_kinds=("moon",)), dict(scanners=(("sonar", 1.0, 0.2, 0.5),)), dict(scanners=(("tilting", 1.0, 0.5, 0.2),)),
                dict(scanners=(("tilting", 0.0, 0.2, 0.5),)), dict(radius_voxels=(20.0, 12.0)), dict(voxel=0.0), dict(voxel_rule="median"),
                dict(scans_per_scene=1)):
        with pytest.raises(InvalidArgumentError):
            OutdoorDataConfig(**bad)
    cfg = OutdoorDataConfig(voxel=0.04, radius_voxels=(10.0, 20.0))
    assert cfg.radius == pytest.approx((0.4, 0.8))  # the radius range follows the voxel
    assert cfg.scanned_by("spinning").scanners == (("spinning", 1.0, 1.0, 2.0),)
    with pytest.raises(InvalidArgumentError):
        dataclasses.replace(cfg, scanners=(("tilting", 1.0, 0.2, 0.7),)).scanned_by("spinning")


def test_set_has_the_scan_set_fields_and_shapes(tiny_set):
    _, data = tiny_set
    assert isinstance(data, ScanPatchSet)
    s, p = len(data), TINY.patch_size
    assert s >= 8
    for name in ("anchor_feats", "pos_feats"):
        assert getattr(data, name).shape == (s, p, 6) and getattr(data, name).dtype == np.float16
    for name in ("anchor_xyz", "pos_xyz"):
        assert getattr(data, name).shape == (s, p, 3)
    assert data.anchor_mask.shape == data.pos_mask.shape == (s, p) and data.anchor_mask[:, 0].all() and data.pos_mask[:, 0].all()
    assert data.pos_axis.shape == (s, 3) and np.allclose(np.linalg.norm(data.pos_axis, axis=1), 1.0, atol=1e-5)
    assert data.seeds_world.shape == (s, 3) and np.all(data.scene == 0)
    lo, hi = TINY.radius
    assert np.all((data.radius >= lo) & (data.radius <= hi))
    # patches are canonical: members inside the unit ball, the seed at the centre
    feats = data.anchor_feats.astype(np.float32)
    assert np.linalg.norm(feats[..., :3], axis=2)[data.anchor_mask].max() <= 1.0 + 1e-2
    assert np.abs(feats[:, 0, :3]).max() < 1e-3
    # the anchor's seed maps within a voxel of the positive's under the true pose
    assert np.linalg.norm(data.anchor_xyz[:, 0].astype(np.float32) * data.radius[:, None], axis=1).max() < TINY.voxel * 1.01


def test_set_is_deterministic_and_cached(tiny_set, monkeypatch):
    cache, first = tiny_set
    again = build_outdoor_set(TINY, 0)
    assert all(np.array_equal(a, b) for a, b in zip(first.arrays().values(), again.arrays().values()))

    def no_build(*args, **kwargs):
        raise AssertionError("the cached set should have been loaded")

    monkeypatch.setattr(dataset, "build_outdoor_set", no_build)
    loaded = load_or_build_outdoor_set(TINY, 0, cache)
    assert all(np.array_equal(a, b) for a, b in zip(first.arrays().values(), loaded.arrays().values()))
    # the data's own seed, or another voxel, is another cache entry
    assert dataset.cache_path(TINY, 0, cache) != dataset.cache_path(dataclasses.replace(TINY, seed=1), 0, cache)
    assert dataset.cache_path(TINY, 0, cache) != dataset.cache_path(dataclasses.replace(TINY, voxel=0.04), 0, cache)
    assert dataset.cache_path(dataclasses.replace(TINY, seed=3), 0, cache) == dataset.cache_path(dataclasses.replace(TINY, seed=3), 5, cache)


def test_another_seed_gives_other_scenes(monkeypatch):
    kinds = []

    def make_scene(rng, kind):
        scene = real(rng, kind)
        kinds.append((kind, float(scene.obstacles.sum())))
        return scene

    real = dataset.make_scene
    monkeypatch.setattr(dataset, "make_scene", make_scene)
    monkeypatch.setattr(dataset, "take_scan", lambda *a, **kw: dataset.Fragment(np.zeros((0, 3)), np.zeros((0, 3)), np.eye(4)))
    cfg = OutdoorDataConfig.tiny(num_scenes=3, scene_kinds=("yard", "park"))
    for seed in (0, 1):
        with pytest.raises(RuntimeError, match="no patch pairs"):  # no scans: only the scenes drawn are under test
            build_outdoor_set(cfg, seed)
    assert [k for k, _ in kinds] == ["yard", "park", "yard"] * 2  # kinds in turn
    assert len({v for _, v in kinds}) == 6


def test_scan_stage_trains_on_the_outdoor_set(tiny_set, tmp_path):
    _, data = tiny_set
    torch.manual_seed(0)
    model = GraphiteNet(graph=GraphConfig(frame="toldi", sampling="spread"))
    stage = ScanStage(steps=3, data=TINY, batch_size=8)
    stage.prepare(0, tiny_set[0], progress=False)
    assert stage.metadata["scan_data"]["patch_pairs"] == len(data) and stage.metadata["scan_data"]["scene_kinds"] == ("park",)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    for step in range(3):
        loss, parts = stage.loss(model, np.random.default_rng(step), torch.device("cpu"))
        assert torch.isfinite(loss) and set(parts) == {"L_D", "L_Vt"}
        opt.zero_grad()
        loss.backward()
        opt.step()
    with pytest.raises(RuntimeError, match="toldi"):  # the network's patch rules must be the data's
        stage.loss(GraphiteNet(), np.random.default_rng(0), torch.device("cpu"))


def test_outdoor_recipe():
    from graphite_train.recipes import OUTDOOR_DATA_FIELDS, recipe

    rec = recipe("graphite-outdoor", quick=True)
    assert rec.config.graph.frame == "toldi" and rec.config.graph.sampling == "spread"
    assert rec.voxel_size == 0.05 and rec.radius_voxels == 16.0 and rec.expects_viewpoint
    (stage,) = rec.stages(rec.config, None, True)
    assert isinstance(stage.data, OutdoorDataConfig) and stage.steps == 40 and stage.data.num_scenes == 2
    assert (stage.data.frame, stage.data.sampling) == (rec.config.graph.frame, rec.config.graph.sampling)
    (full,) = recipe("graphite-outdoor").stages(recipe("graphite-outdoor").config, None, False)
    lo, hi = full.data.radius_voxels
    assert lo < rec.radius_voxels < hi and full.data.patch_size == rec.patch_size == OUTDOOR_DATA_FIELDS["patch_size"]


@pytest.mark.slow
def test_outdoor_recipe_quick_run_writes_loadable_weights(tmp_path):
    from graphite_features.weights import load_weights
    from graphite_train.recipes import recipe, run_recipe

    out = tmp_path / "outdoor.pt"
    run_recipe(recipe("graphite-outdoor", quick=True), out, mesh_dir=data_path("meshes"), quick=True, progress=False)
    model, meta = load_weights(out)
    assert meta["recipe"] == "graphite-outdoor" and meta["scan_data"]["voxel"] == 0.05
    assert model.graph_config.frame == "toldi"


def test_statistics_tell_planes_from_foliage():
    rng = np.random.default_rng(0)
    plane = np.c_[rng.uniform(-3, 3, (4000, 2)), rng.normal(0, 0.003, 4000)] + [5.0, 0.0, 0.0]
    blob = rng.normal(0, 0.5, (4000, 3)) + [-5.0, 0.0, 1.0]
    from scipy.spatial import cKDTree

    assert np.nanmax(planarity(plane, cKDTree(plane), np.arange(100), 0.8)) < 0.001
    assert np.nanmin(planarity(blob, cKDTree(blob), np.arange(100), 0.8)) > 0.1
    s = scan_statistics(np.vstack([plane, blob]))
    assert s["points"] == 8000 and s["planar_share"] == pytest.approx(0.5, abs=0.1)
    assert s["range_4_6"] > 0.4 and sum(v for k, v in s.items() if k.startswith("range_") and k.count("_") == 2) == pytest.approx(1.0)
    table = format_table({"a": s, "b": s})
    assert table.splitlines()[0].split() == ["statistic", "a", "b"] and "planar_share" in table


def test_eth_scenes_are_read_with_their_pairs():
    scans, pairs = eth_scene(data_path("scans", "eth_gazebo_summer"))
    assert len(scans) == 32 and len(pairs) == 184
    assert all(40000 * 0.8 < len(s) < 70000 and s.dtype == np.float64 for s in scans[:3])
    i, j, T = pairs[0]
    assert (i, j) == (0, 1) and T.shape == (4, 4) and np.allclose(T[3], [0, 0, 0, 1])
    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-4) and T[0, 3] == pytest.approx(0.756539)  # the file's first record
