"""register_described gives register's result from descriptors kept outside it (with either estimator and
the dense pass), refuses what is not prepared, the default estimator's consensus stage runs for Graphite and
FPFH, and the benchmark's cached path is register exactly."""

import dataclasses

import numpy as np
import pytest
from conftest import data_path, rigid

import graphite_features as gf
from graphite_features.errors import InvalidArgumentError
from graphite_features.metrics import relative_pose_errors
from graphite_features.pipeline import describe_cloud, pick_seeds, prepare_cloud
from graphite_features.registration import register_described

#: Forces the consensus estimator's second stage on every pair.
ALWAYS = 10**9


@pytest.fixture(scope="module")
def object_pair(duck_cloud):
    T = rigid(seed=5, translation=(0.2, -0.1, 0.3))
    src = np.ascontiguousarray(duck_cloud[:, :3])
    return src, src[np.random.default_rng(0).permutation(len(src))] @ T[:3, :3].T + T[:3, 3], T


def _described(src, tgt, voxel, features, seed, viewpoint, config):
    """The clouds prepared and described as register does, and the dense pass's callable."""
    clouds = [prepare_cloud(c, voxel, config=config) for c in (src, tgt)]
    seeds = [pick_seeds(c, features, config=config, seed=seed + k) for k, c in enumerate(clouds)]
    common = dict(features=features, voxel_size=voxel, config=config, viewpoint=viewpoint)
    first = [describe_cloud(c, s, **common) for c, s in zip(clouds, seeds)]

    def more():
        extra = [np.setdiff1d(pick_seeds(c, features, config=config, seed=seed + k, scale=2), s)
                 for k, (c, s) in enumerate(zip(clouds, seeds))]
        return tuple(describe_cloud(c, e, **common) for c, e in zip(clouds, extra))

    return clouds, first, more


@pytest.mark.parametrize("changes", [{}, {"estimator": "consensus", "weak_support": ALWAYS},
                                     {"estimator": "consensus", "weak_support": ALWAYS, "dense_pass": True}])
@pytest.mark.parametrize("kind", ["graphite", "fpfh"])
def test_register_described_is_register_bit_for_bit(kind, changes, object_pair, object_extractor):
    src, tgt, _ = object_pair
    features = object_extractor.replace(num_seeds=100, num_threads=1) if kind == "graphite" else "fpfh"
    config = dataclasses.replace(gf.RegistrationConfig(num_seeds=400), **changes)
    viewpoint = (0.0, 0.0, 3.0)
    clouds, first, more = _described(src, tgt, 0.05, features, 2, viewpoint, config)
    called = []
    composed = register_described(*clouds, *first, 0.05, more=lambda: called.append(1) or more(), seed=2, viewpoint=viewpoint,
                                  config=config, num_threads=1)
    registered = gf.register(src, tgt, 0.05, features=features, seed=2, viewpoint=viewpoint, config=config, num_threads=1)
    np.testing.assert_array_equal(np.asarray(composed.transformation), np.asarray(registered.transformation))
    assert composed.fitness == registered.fitness
    assert len(called) == int(config.dense_pass)


def test_the_consensus_estimator_registers_the_pair(object_pair, object_extractor):
    src, tgt, T = object_pair
    config = gf.RegistrationConfig(estimator="consensus", weak_support=ALWAYS)
    result = gf.register(src, tgt, 0.05, features=object_extractor.replace(num_seeds=300), config=config, num_threads=1)
    rre, rte = relative_pose_errors(result.transformation, T)
    assert rre < 2.0 and rte < 0.02 and result.fitness > 0.8


def test_register_described_refuses_what_is_not_prepared(object_pair):
    src, tgt, _ = object_pair
    clouds = [prepare_cloud(c, 0.05) for c in (src, tgt)]
    features = (np.ones((5, 4)), np.arange(5))
    with pytest.raises(InvalidArgumentError, match="source must be a PointSet from prepare_cloud"):
        register_described(src, clouds[1], features, features, 0.05)
    with pytest.raises(InvalidArgumentError, match="target_features must be descriptors"):
        register_described(*clouds, features, (np.ones((5, 4)), np.arange(4)), 0.05)
    with pytest.raises(InvalidArgumentError, match="target_features must be descriptors"):
        register_described(*clouds, features, (np.ones((5, 4)), np.arange(5) + 10**6), 0.05)
    with pytest.raises(InvalidArgumentError, match="voxel_size"):
        register_described(*clouds, features, features, 0.0)


@pytest.mark.parametrize("bad, message", [({"estimator": "magic"}, "estimator must be one of"),
                                          ({"dense_pass": 1}, "dense_pass must be True or False"),
                                          ({"match_candidates": 1.5}, "match_candidates must be an integer"),
                                          ({"weak_support": 0}, "weak_support must be an integer")])
def test_the_estimator_options_are_checked(bad, message):
    with pytest.raises(InvalidArgumentError, match=message):
        gf.RegistrationConfig(**bad)


@pytest.mark.slow
def test_the_benchmark_s_cached_path_is_register_on_a_real_pair(tmp_path):
    """Graphite at register's defaults (1500 patches, three radii, sensor at the origin) on one validation pair."""
    from graphite_bench.described import Described
    from graphite_bench.stage_recall import fragment, register_cached

    data = data_path()
    src, tgt = fragment(data, "3dmatch_hotel_umd1", 7), fragment(data, "3dmatch_hotel_umd1", 6)
    described = Described("graphite", folder=tmp_path)
    cached, _, _ = register_cached(described, src, tgt, gf.RegistrationConfig())
    again, _, _ = register_cached(Described("graphite", folder=tmp_path), src, tgt, gf.RegistrationConfig())
    direct = gf.register(np.load(src).astype(np.float64), np.load(tgt).astype(np.float64), 0.025, viewpoint=(0.0, 0.0, 0.0),
                         num_threads=1)
    np.testing.assert_array_equal(np.asarray(cached.transformation), np.asarray(direct.transformation))
    np.testing.assert_array_equal(np.asarray(again.transformation), np.asarray(direct.transformation))
    # each fragment's full description and its first pass (the cascade's), computed once and read back
    assert described.misses == 2 and len(list(tmp_path.rglob("*.npz"))) == 4


@pytest.mark.slow
@pytest.mark.parametrize("features, changes", [("fpfh", {}), ("graphite", {"estimator": "consensus", "weak_support": ALWAYS,
                                                                            "dense_pass": True})])
def test_the_cached_path_is_register_for_fpfh_and_the_dense_consensus(tmp_path, features, changes):
    from graphite_bench.described import Described
    from graphite_bench.stage_recall import fragment, register_cached

    data = data_path()
    config = gf.RegistrationConfig(**changes)
    src, tgt = fragment(data, "3dmatch_home_at", 50), fragment(data, "3dmatch_home_at", 2)
    cached, _, _ = register_cached(Described(features, folder=tmp_path), src, tgt, config)
    direct = gf.register(np.load(src).astype(np.float64), np.load(tgt).astype(np.float64), 0.025, features=features,
                         viewpoint=(0.0, 0.0, 0.0), config=config, num_threads=1)
    np.testing.assert_array_equal(np.asarray(cached.transformation), np.asarray(direct.transformation))


@pytest.mark.parametrize("kind", ["graphite", "fpfh"])
def test_the_default_estimator_runs_the_consensus_stage_for_both_describers(kind, object_pair, object_extractor):
    """The default is "consensus"; with every pair's support called weak, its stage runs for Graphite and FPFH
    alike and registers the pair; "ransac" never runs it."""
    src, tgt, T = object_pair
    features = object_extractor.replace(num_seeds=300) if kind == "graphite" else "fpfh"
    assert gf.RegistrationConfig().estimator == "consensus"
    for estimator, expected in (("consensus", True), ("ransac", False)):
        stages = []
        config = gf.RegistrationConfig(num_seeds=1000, weak_support=ALWAYS, estimator=estimator)
        result = gf.register(src, tgt, 0.05, features=features, config=config, num_threads=1,
                             progress=lambda stage, done, total, seen=stages: seen.append(stage))
        assert ("consensus" in stages) == expected
        rre, rte = relative_pose_errors(result.transformation, T)
        assert rre < 5.0 and rte < 0.05


def test_the_stage_benchmark_takes_a_model_name_or_weights_file_and_refuses_anything_else(tmp_path, capsys):
    """``--features`` names graphite, fpfh, a bundled model or a weights file; the cache keys each model apart."""
    from graphite_bench.described import Described
    from graphite_bench.stage_recall import main

    with pytest.raises(SystemExit) as stopped:
        main(["--features", "graphite", "no-such-model", "--cache", str(tmp_path)])
    assert stopped.value.code == 2 and "no-such-model" in capsys.readouterr().err
    default, objects = Described("graphite"), Described("graphite-objects")
    assert objects.describer.model_name == "graphite-objects" and default.describer.model_name == "graphite-scans"
    assert objects._key["weights_sha256"] != default._key["weights_sha256"]
