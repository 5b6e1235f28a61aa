"""register(): recovers known motions with FPFH and Graphite, and on the real 3DMatch pair."""

import numpy as np
import pytest
from conftest import data_path, rigid

import graphite_features as gf
from graphite_features.errors import InvalidArgumentError, InvalidPointCloudError
from graphite_features.matching import match
from graphite_features.metrics import relative_pose_errors, rotation_error_deg
from graphite_features.registration import default_extractor, estimate_voxel_size
from graphite_features.weights import load_weights, save_weights


@pytest.fixture(scope="module")
def object_pair(duck_cloud):
    T = rigid(seed=5, translation=(0.2, -0.1, 0.3))
    src = duck_cloud[:, :3]
    rng = np.random.default_rng(0)
    tgt = src[rng.permutation(len(src))] @ T[:3, :3].T + T[:3, 3]
    return src, tgt, T


def test_fpfh_recovers_known_motion(object_pair):
    src, tgt, T = object_pair
    result = gf.register(src, tgt, voxel_size=0.05, features="fpfh")
    assert rotation_error_deg(result.transformation, T) < 2.0
    assert np.linalg.norm(result.transformation[:3, 3] - T[:3, 3]) < 0.02
    assert result.fitness > 0.8


def test_graphite_path_recovers_known_motion(object_pair, object_extractor):
    """Graphite descriptors (seeded random weights) + RANSAC find the 168 deg motion of the duck.

    The coarse pose (icp=False) is what the descriptors earn: with each cloud's descriptors
    shuffled, RANSAC lands 38 deg off at fitness 0.51, yet ICP still pulls that into the basin,
    so only the coarse check tells Graphite's matches from none (seeds 0-5: at most 3.2 deg, 0.018).
    """
    src, tgt, T = object_pair
    coarse = gf.register(src, tgt, voxel_size=0.05, features=object_extractor.replace(num_seeds=300), icp=False)
    rre, rte = relative_pose_errors(coarse.transformation, T)
    assert rre < 5.0 and rte < 0.05, f"coarse pose off by {rre:.2f} deg, {rte:.4f} (voxel 0.05)"
    assert coarse.fitness > 0.8
    refined = gf.register(src, tgt, voxel_size=0.05, features=object_extractor.replace(num_seeds=300))
    rre, rte = relative_pose_errors(refined.transformation, T)
    assert rre < 2.0 and rte < 0.02, f"refined pose off by {rre:.2f} deg, {rte:.4f}"
    assert refined.fitness > 0.8


@pytest.mark.slow
def test_real_3dmatch_pair_with_fpfh():
    folder = data_path("scans", "3dmatch_pair")
    src, ref, gt = (np.load(folder / f) for f in ("src.npy", "ref.npy", "gt.npy"))
    result = gf.register(src, ref, voxel_size=0.025, features="fpfh")
    assert rotation_error_deg(result.transformation, gt) < 15
    assert np.linalg.norm(result.transformation[:3, 3] - gt[:3, 3]) < 0.3


def test_reproducible_for_a_seed(object_pair):
    src, tgt, _ = object_pair
    runs = [gf.register(src, tgt, voxel_size=0.05, features="fpfh", seed=3).transformation for _ in range(3)]
    for r in runs[1:]:
        np.testing.assert_array_equal(r, runs[0])


def test_without_icp_and_inputs_untouched(object_pair):
    src, tgt, T = object_pair
    src_copy = src.copy()
    result = gf.register(src, tgt, voxel_size=0.05, features="fpfh", icp=False)
    assert rotation_error_deg(result.transformation, T) < 5.0
    np.testing.assert_array_equal(src, src_copy)


def test_voxel_size_estimate(object_pair):
    from graphite_train.meshes import load_unit_mesh

    src, _, _ = object_pair
    area = load_unit_mesh(data_path("meshes", "duck.ply")).area
    spacing = np.sqrt(area / len(src))  # mean spacing of a uniform surface sample
    assert 0.8 * spacing < estimate_voxel_size(src) < 1.25 * spacing
    grid = np.stack(np.meshgrid(np.arange(40), np.arange(40), [0.0]), -1).reshape(-1, 3) * 0.025
    assert 0.02 < estimate_voxel_size(grid) < 0.03  # a voxelised plane: its grid step


def test_register_option_errors(object_pair):
    src, tgt, _ = object_pair
    with pytest.raises(InvalidArgumentError, match="features"):
        gf.register(src, tgt, features="shot")
    with pytest.raises(InvalidArgumentError, match="voxel_size"):
        gf.register(src, tgt, voxel_size=-1)
    with pytest.warns(gf.GraphiteWarning, match="voxel_size=10 is .*x the source's estimated"), \
            pytest.warns(gf.GraphiteWarning, match="voxel_size=10 is .*x the target's estimated"), \
            pytest.raises(InvalidArgumentError, match="voxel_size=10"):
        gf.register(src, tgt, voxel_size=10.0, features="fpfh")
    with pytest.raises(InvalidPointCloudError, match="source"):
        gf.register(np.zeros((3, 3)), tgt)


def test_match_mutual_and_dimension_check():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(50, 8)).astype(np.float32)
    b = a[::-1].copy()
    pairs = match(a, b)
    assert pairs.dtype == np.int32 and pairs.shape == (50, 2)
    np.testing.assert_array_equal(pairs[:, 1], 49 - pairs[:, 0])
    extra = np.vstack([b, a[:5] + 1e-3])  # near-duplicates make some one-way matches non-mutual
    assert len(match(a, extra, mutual=False)) == 50
    assert len(match(extra, a, mutual=True)) == 50
    with pytest.raises(InvalidArgumentError, match="dimensions differ"):
        match(a, rng.normal(size=(5, 4)))


@pytest.mark.slow
def test_real_3dmatch_pair_with_the_default_model():
    folder = data_path("scans", "3dmatch_pair")
    src, ref, gt = (np.load(folder / f) for f in ("src.npy", "ref.npy", "gt.npy"))
    # default: Graphite, graphite-scans; each fragment is in its own camera's frame
    result = gf.register(src, ref, voxel_size=0.025, viewpoint=(0, 0, 0))
    assert rotation_error_deg(result.transformation, gt) < 15
    assert np.linalg.norm(result.transformation[:3, 3] - gt[:3, 3]) < 0.3
    assert gf.assess_registration(src, ref, result, 0.025).success


def test_bundled_models_are_the_trained_ones():
    _, meta = load_weights("graphite-scans")  # trained on synthetic scans only, from its committed command
    assert meta["seed"] == 0 and meta["steps"] == 5000 and meta["width"] == 2 and meta["init"] is None
    assert (meta["frame"], meta["sampling"], meta["furniture"], meta["clutter"]) == ("toldi", "spread", [12, 20], [50, 100])
    assert "--furniture 12 20 --clutter 50 100" in meta["command"] and "3dmatch" not in meta["command"]
    model, meta = load_weights("graphite-objects")
    assert meta["train"]["stage"] == "both" and meta["train"]["seed"] == 0
    assert meta["train"]["stage1_steps"] == 4000 and meta["train"]["stage2_steps"] == 4000
    held_out = {"boolean.ply", "capsule.ply", "cylinder.ply", "duck.ply", "large_block_obb.ply", "pins.ply", "tube.ply"}
    assert not held_out & set(meta["training_meshes"]), "held-out meshes must not be trained on"


class _RecordingExtractor(gf.GraphiteExtractor):
    """An extractor that records what register asks it to describe."""

    def describe(self, ps, seed_idx, **kwargs):
        self.calls.append((self.patch_radius, len(seed_idx)))
        return super().describe(ps, seed_idx, **kwargs)


def test_register_honours_the_extractor_it_is_given(object_pair, random_net):
    src, tgt, _ = object_pair
    ext = _RecordingExtractor(weights=random_net, patch_radius=0.3, patch_size=64, num_seeds=40, seed_method="random")
    ext.calls = []
    gf.register(src, tgt, voxel_size=0.05, features=ext, icp=False)
    assert ext.calls == [(0.3, 40), (0.3, 40)]  # its radius and seed count, not 10 voxels / 2000
    ext.calls = []
    gf.register(src, tgt, voxel_size=0.05, features=ext, icp=False, config=gf.RegistrationConfig(graphite_num_seeds=25))
    assert ext.calls == [(0.3, 40), (0.3, 40)]  # the config's counts are for the default extractor only


def test_register_default_extractor_follows_the_voxel(object_pair, tmp_path, random_net, monkeypatch):
    src, tgt, _ = object_pair
    seen = []
    original = gf.GraphiteExtractor.describe
    monkeypatch.setattr(gf.GraphiteExtractor, "describe",
                        lambda self, ps, idx, **kw: seen.append(self.patch_radius) or original(self, ps, idx, **kw))
    weights = save_weights(random_net, tmp_path / "w.pt")
    gf.register(src, tgt, voxel_size=0.05, features=weights, config=gf.RegistrationConfig(graphite_num_seeds=30), icp=False)
    assert seen == [pytest.approx(0.5), pytest.approx(0.5)]  # a file without settings: 10 voxels
    seen.clear()
    gf.register(src, tgt, voxel_size=0.05, features=str(weights), config=gf.RegistrationConfig(graphite_num_seeds=30,
                patch_radius_factor=4.0), icp=False)
    assert seen == [pytest.approx(0.2), pytest.approx(0.2)]  # a path as text, and the config's factor
    for bad in ("fphf", 3, None):
        with pytest.raises(InvalidArgumentError, match="features must be 'graphite', 'fpfh', a bundled model's name"):
            gf.register(src, tgt, voxel_size=0.05, features=bad)


def test_default_seed_counts_graphite_1500_fpfh_5000(monkeypatch):
    """register's default Graphite extractor describes 1500 patches per cloud (the filter runs in
    docs/benchmarks.md), FPFH matches at 5000; an explicit num_seeds wins for both."""
    from graphite_features import registration as registration_module

    folder = data_path("scans", "3dmatch_pair")
    src, ref = np.load(folder / "src.npy"), np.load(folder / "ref.npy")
    seen = []

    class Stop(Exception):
        pass

    def spy(ps, seeds, **kwargs):
        seen.append(len(seeds))
        raise Stop

    monkeypatch.setattr(registration_module, "describe_cloud", spy)
    full = gf.RegistrationConfig(cascade=False)  # the cascade's first pass describes a part of them first
    few = gf.RegistrationConfig(num_seeds=300, graphite_num_seeds=400, cascade=False)
    for kwargs in (dict(config=full), dict(features="fpfh"), dict(config=few), dict(features="fpfh", config=few)):
        with pytest.raises(Stop):
            gf.register(src, ref, voxel_size=0.025, **kwargs)
    assert seen == [1500, 5000, 400, 300]
    first = []

    def first_pass(self, ps, seeds, **kwargs):
        first.append((len(seeds), self.options.radius_scales))
        raise Stop

    monkeypatch.setattr(gf.GraphiteExtractor, "describe", first_pass)
    with pytest.raises(Stop):
        gf.register(src, ref, voxel_size=0.025, num_threads=1)
    assert first == [(500, (1.0,))]


def test_device_goes_through_the_extractor(object_pair, random_net):
    """register has no device option: a GPU extractor is passed as features (default_extractor
    builds register's own at a voxel); a bad device fails when the extractor is built."""
    src, tgt, _ = object_pair
    assert default_extractor(0.05, random_net, device="cpu").device.type == "cpu"
    with pytest.raises(InvalidArgumentError, match="'mps' is not supported"):
        default_extractor(0.05, random_net, device="mps")
    with pytest.raises(TypeError, match="device"):
        gf.register(src, tgt, device="cpu")


def test_viewpoint_reaches_graphite_frames_and_fpfh_normals(monkeypatch, object_pair, object_extractor, random_net):
    import open3d as o3d


    used, normals = [], []
    real_describe, real_fpfh = gf.GraphiteExtractor.describe, o3d.pipelines.registration.compute_fpfh_feature

    def recording(self, ps, seeds, **kw):
        used.append(kw.get("viewpoint"))
        return real_describe(self, ps, seeds, **kw)

    def fpfh(pcd, param, **kw):
        normals.append((np.asarray(pcd.points).copy(), np.asarray(pcd.normals).copy()))
        return real_fpfh(pcd, param, **kw)

    monkeypatch.setattr(gf.GraphiteExtractor, "describe", recording)
    monkeypatch.setattr(o3d.pipelines.registration, "compute_fpfh_feature", fpfh)
    src, tgt, _ = object_pair
    viewpoint = (0.0, 0.0, 5.0)
    few = gf.RegistrationConfig(graphite_num_seeds=20, num_seeds=50)
    # the first runs the cascade (the extractor's 1500 seeds), the second cannot (20 seeds)
    gf.register(src, tgt, features=default_extractor(0.05, random_net), config=few, icp=False, viewpoint=viewpoint, num_threads=1)
    gf.register(src, tgt, features=object_extractor.replace(num_seeds=20), icp=False, viewpoint=viewpoint, num_threads=1)
    assert len(used) >= 4 and all(v is not None and np.allclose(v, viewpoint) for v in used)
    used.clear()
    gf.register(src, tgt, features=object_extractor.replace(num_seeds=20), icp=False, viewpoint=(viewpoint, None), num_threads=1)
    assert np.allclose(used[0], viewpoint) and used[1] is None  # one position per cloud
    gf.register(src, tgt, features="fpfh", config=few, icp=False, viewpoint=viewpoint)
    assert len(normals) == 2
    for pts, nrm in normals:
        assert (np.einsum("ij,ij->i", np.asarray(viewpoint) - pts, nrm) >= 0).all()
    with pytest.raises(InvalidArgumentError, match="viewpoint"):
        gf.register(src, tgt, viewpoint=(0, 0))
