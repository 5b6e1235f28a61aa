"""Named bundled models: loading by name, the settings each file carries, overrides, scale, sensor position."""

import warnings

import numpy as np
import open3d as o3d
import pytest

import graphite_features as gf
from graphite_features import extractor as extractor_module
from graphite_features.bundled import DEFAULT_MODEL, MODEL_NAMES, model_path
from graphite_features.cli import main
from graphite_features.demo import load_sample_pair
from graphite_features.errors import InvalidArgumentError, WeightsError
from graphite_features.network import GraphiteNet
from graphite_features.weights import LEGACY_SETTINGS, ModelSettings, load_weights, settings_from_metadata, state_dict_checksum


@pytest.fixture(scope="module")
def scan():
    """The bundled real 3DMatch source fragment (2.5 cm, metres, in its camera's frame)."""
    src, _, _ = load_sample_pair()
    return src.astype(np.float64)


def test_list_models_names_the_bundled_files_default_first():
    assert gf.list_models() == list(MODEL_NAMES) == ["graphite-scans", "graphite-objects", "graphite-outdoor"]
    assert DEFAULT_MODEL == "graphite-scans"
    for name in gf.list_models():
        assert model_path(name).is_file()


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_every_named_model_loads_and_describes(name, scan):
    ext = gf.GraphiteExtractor(weights=name, num_seeds=64, viewpoint=(0, 0, 0))
    assert ext.model_name == name
    keypoints, descriptors, scores = ext.compute(scan)
    assert descriptors.shape == (64, 32) and np.isfinite(descriptors).all()
    np.testing.assert_allclose(np.linalg.norm(descriptors, axis=1), 1.0, atol=1e-5)
    assert keypoints.shape == (64, 3) and ((scores >= 0) & (scores <= 1)).all()
    _, metadata = load_weights(name)
    card = metadata["model"]
    assert card["name"] == name and card["version"] and card["trained_on"] and card["headline"]


def test_each_file_carries_its_settings_and_the_extractor_follows_them():
    scans, objects, outdoor = (gf.GraphiteExtractor(weights=n) for n in MODEL_NAMES)
    for ext in (scans, objects, outdoor):
        assert ext.settings == settings_from_metadata(load_weights(ext.model_name)[1])
    assert outdoor.settings.expects_viewpoint and outdoor.settings.voxel_size == 0.05
    assert gf.GraphiteExtractor(weights="graphite-outdoor", voxel_size=0.05).patch_radius == pytest.approx(0.80)
    assert scans.settings.expects_viewpoint and not objects.settings.expects_viewpoint
    assert scans.settings.patch_radius_voxels == 16 and objects.settings.patch_radius_voxels == 10
    assert (scans.model.graph_config.frame, scans.model.graph_config.sampling) == ("toldi", "spread")
    assert (objects.model.graph_config.frame, objects.model.graph_config.sampling) == ("shot", "nearest")
    # with a voxel size the radius is the model's in voxels, exactly
    assert gf.GraphiteExtractor(weights="graphite-scans", voxel_size=0.025).patch_radius == pytest.approx(0.40)
    assert gf.GraphiteExtractor(weights="graphite-objects", voxel_size=0.025).patch_radius == pytest.approx(0.25)
    assert scans.patch_size == scans.settings.patch_size


def test_without_a_voxel_size_the_radius_follows_the_point_spacing(scan):
    ext = gf.GraphiteExtractor(weights="graphite-scans")
    assert ext.patch_radius is None  # it follows each cloud
    spacing = gf.patches.point_spacing(scan)
    assert ext.radius_for(scan) == pytest.approx(ext.settings.patch_radius_spacings * spacing)
    # calibrated so that a 2.5 cm voxel grid gets about the 0.40 m the model was evaluated at
    assert 0.34 < ext.radius_for(scan) < 0.46


def test_explicit_arguments_override_the_file(scan):
    ext = gf.GraphiteExtractor(weights="graphite-scans", patch_radius=0.3, patch_size=100, voxel_size=0.025, viewpoint=(0, 0, 0))
    assert (ext.patch_radius, ext.patch_size) == (0.3, 100)
    knn = gf.GraphiteExtractor(weights="graphite-scans", patch_radius="knn")
    assert knn.patch_radius == "knn" and knn.radius_for(scan) is None
    seen = []
    original = extractor_module.gather_patches_at_radii
    try:
        extractor_module.gather_patches_at_radii = lambda tree, pts, seeds, radii, n, **kw: seen.append((list(radii), n)) or original(
            tree, pts, seeds, radii, n, **kw)
        ext.compute(scan, seeds=np.arange(10))
    finally:
        extractor_module.gather_patches_at_radii = original
    assert seen == [([0.3], 100)]
    with pytest.raises(InvalidArgumentError, match="patch_radius"):
        gf.GraphiteExtractor(weights="graphite-scans", patch_radius="auto")


def test_millimetre_and_metre_copies_give_the_same_descriptors(scan):
    idx = np.arange(0, len(scan), 97)
    metres = gf.GraphiteExtractor(viewpoint=None).compute_descriptors(scan, seeds=idx)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", gf.GraphiteWarning)  # the missing-sensor note is not under test here
        millimetres = gf.GraphiteExtractor().compute_descriptors(scan * 1000.0, seeds=idx)
    np.testing.assert_allclose(millimetres, metres, atol=2e-4)
    # the sensor position scales with the cloud as well
    a = gf.GraphiteExtractor(viewpoint=(0.1, 0.2, 0.3)).compute_descriptors(scan, seeds=idx)
    b = gf.GraphiteExtractor(viewpoint=(100.0, 200.0, 300.0)).compute_descriptors(scan * 1000.0, seeds=idx)
    np.testing.assert_allclose(a, b, atol=2e-4)


def test_unknown_model_name_is_one_short_error_listing_the_names():
    with pytest.raises(WeightsError) as info:
        gf.GraphiteExtractor(weights="graphite-lidar")
    message = str(info.value)
    assert "graphite-lidar" in message and all(n in message for n in MODEL_NAMES) and "\n" not in message
    with pytest.raises(WeightsError, match="graphite-scans, graphite-objects"):
        load_weights("nope")


def test_a_path_still_works(tmp_path):
    path = tmp_path / "copy.pt"
    path.write_bytes(model_path("graphite-objects").read_bytes())
    ext = gf.GraphiteExtractor(weights=str(path))
    assert ext.model_name == "graphite-objects" and ext.settings.patch_radius_voxels == 10


def test_a_caller_network_is_copied_not_moved():
    net = GraphiteNet()
    net.train()
    ext = gf.GraphiteExtractor(weights=net)
    assert net.training and ext.model is not net and not ext.model.training
    assert ext.settings == LEGACY_SETTINGS


def test_settings_round_trip_and_refuse_bad_values():
    s = ModelSettings(patch_radius_voxels=16, patch_radius_spacings=19.2, patch_size=225, expects_viewpoint=True, voxel_size=0.025)
    assert ModelSettings.from_dict(s.to_dict()) == s
    with pytest.raises(InvalidArgumentError):
        ModelSettings(patch_radius_voxels=0)
    with pytest.raises(WeightsError, match="inference settings"):
        settings_from_metadata({"inference": {"patch_radius_voxels": 16, "colour": "red"}})


def test_register_radius_scales_come_from_the_file_and_are_checked():
    two = ModelSettings(register_radius_scales=[1.0, 0.75])  # as a weights file stores them
    assert two.register_radius_scales == (1.0, 0.75) and ModelSettings.from_dict(two.to_dict()) == two
    assert ModelSettings().register_radius_scales == (1.0,)  # a file that does not say: one radius
    for bad in ((), (1.0, 0.0), "wide"):
        with pytest.raises(InvalidArgumentError, match="register_radius_scales"):
            ModelSettings(register_radius_scales=bad)
    with pytest.raises(WeightsError, match="register_radius_scales"):
        settings_from_metadata({"inference": {"register_radius_scales": [1.0, -1.0]}})
    assert gf.GraphiteExtractor(weights="graphite-scans").settings.register_radius_scales == (1.0, 0.75, 0.5)
    assert gf.GraphiteExtractor(weights="graphite-objects").settings.register_radius_scales == (1.0,)
    assert gf.GraphiteExtractor(weights="graphite-scans").options.radius_scales == (1.0,)  # the extractor itself: one radius


def test_scan_model_warns_once_without_a_sensor_position(scan, monkeypatch):
    monkeypatch.setattr(extractor_module, "_warned_no_viewpoint", set())
    ext = gf.GraphiteExtractor(weights="graphite-scans", num_seeds=20)
    with pytest.warns(gf.GraphiteWarning, match="carries no sensor position"):
        ext.compute(scan)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ext.compute(scan)  # once per model
        gf.GraphiteExtractor(weights="graphite-objects", num_seeds=20).compute(scan)  # the object model expects none


def test_a_cloud_that_carries_its_sensor_position_uses_it(scan, tmp_path):
    idx = np.arange(0, len(scan), 211)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scan))
    path = tmp_path / "scan.pcd"
    o3d.io.write_point_cloud(str(path), pcd)  # Open3D writes VIEWPOINT 0 0 0 1 0 0 0
    assert np.array_equal(gf.read_point_cloud(path).viewpoint, [0.0, 0.0, 0.0])
    ext = gf.GraphiteExtractor(weights="graphite-scans")
    from_file = ext.compute_descriptors(str(path), seeds=idx)
    given = ext.replace(viewpoint=(0, 0, 0)).compute_descriptors(scan, seeds=idx)
    elsewhere = ext.replace(viewpoint=(5.0, 5.0, 5.0)).compute_descriptors(str(path), seeds=idx)  # the caller's wins
    np.testing.assert_allclose(from_file, given, atol=1e-6)
    assert not np.allclose(elsewhere, given, atol=1e-3)


@pytest.mark.slow
def test_register_and_drop_in_take_a_model_by_name(scan, monkeypatch):
    src, tgt, gt = load_sample_pair()
    used = []
    original = gf.GraphiteExtractor.describe
    monkeypatch.setattr(gf.GraphiteExtractor, "describe",
                        lambda self, ps, idx, **kw: used.append(self.model_name) or original(self, ps, idx, **kw))
    result = gf.register(src, tgt, 0.025, features="graphite-objects", config=gf.RegistrationConfig(graphite_num_seeds=300),
                         icp=False, viewpoint=(0, 0, 0))
    assert used == ["graphite-objects", "graphite-objects"]  # both clouds described by the named model
    assert np.asarray(result.transformation).shape == (4, 4)
    feat = gf.compute_graphite_feature(scan[:3000], None, indices=np.arange(50), weights="graphite-objects")
    assert (feat.dimension(), feat.num()) == (32, 50)
    direct = gf.GraphiteExtractor(weights="graphite-objects").compute_descriptors(scan[:3000], seeds=np.arange(50))
    np.testing.assert_allclose(np.asarray(feat.data).T, direct, atol=1e-6)
    with pytest.raises(InvalidArgumentError, match="integers"):
        gf.compute_graphite_feature(scan[:3000], None, indices=[0.5, 1.5], weights="graphite-objects")


@pytest.mark.slow
def test_register_takes_one_viewpoint_per_cloud(monkeypatch):
    src, tgt, _ = load_sample_pair()
    seen = []
    original = gf.GraphiteExtractor.describe

    def spy(self, ps, idx, **kw):
        seen.append(None if kw.get("viewpoint") is None else tuple(kw["viewpoint"]))
        return original(self, ps, idx, **kw)

    monkeypatch.setattr(gf.GraphiteExtractor, "describe", spy)
    few = gf.RegistrationConfig(graphite_num_seeds=100)
    gf.register(src, tgt, 0.025, config=few, icp=False, viewpoint=((1, 2, 3), (4, 5, 6)))
    gf.register(src, tgt, 0.025, config=few, icp=False, viewpoint=np.array([[0, 0, 0], [4, 5, 6]]))
    gf.register(src, tgt, 0.025, config=few, icp=False, viewpoint=(7, 8, 9))
    assert seen == [(1, 2, 3), (4, 5, 6), (0, 0, 0), (4, 5, 6), (7, 8, 9), (7, 8, 9)]
    for bad, name in (((1, 2), "viewpoint"), (((1, 2, 3), (1, 2)), r"viewpoint\[1\]"), (np.zeros((3, 3)), "viewpoint")):
        with pytest.raises(InvalidArgumentError, match=name):
            gf.register(src, tgt, 0.025, viewpoint=bad)


def test_models_command_describes_each_model_from_its_file(capsys):
    assert main(["models"]) == 0
    blocks = capsys.readouterr().out.strip().split("\n\n")
    assert [b.split()[0] for b in blocks] == list(MODEL_NAMES)
    for name, block in zip(MODEL_NAMES, blocks):
        model, metadata = load_weights(name)
        settings = settings_from_metadata(metadata)
        assert state_dict_checksum(model.state_dict()) in block and "parameters" in block and "trained on:" in block
        assert f"{settings.patch_radius_voxels:g} voxels" in block and f"{settings.patch_size} {model.graph_config.sampling} members" in block
        assert metadata["model"]["headline"] in block
    assert "(the default)" in blocks[0] and "sensor position expected" in blocks[0]
    assert "(the default)" not in blocks[1] and "no sensor position needed" in blocks[1]
    assert main(["models", "graphite-objects", "--card"]) == 0
    assert capsys.readouterr().out == load_weights("graphite-objects")[1]["card"]
    assert main(["models", "--card"]) == 1  # one model's card at a time


def test_cli_weights_takes_a_name(tmp_path, capsys):
    src, _, _ = load_sample_pair()
    cloud = tmp_path / "src.npy"
    np.save(cloud, src[:4000])
    assert main(["describe", str(cloud), "-o", str(tmp_path / "out"), "--weights", "graphite-objects", "--seeds", "30", "-q"]) == 0
    with np.load(tmp_path / "out.npz") as z:
        assert z["descriptors"].shape == (30, 32)
    assert main(["describe", str(cloud), "-o", str(tmp_path / "bad"), "--weights", "graphite-nope", "-q"]) == 1
    assert "bundled models: graphite-scans, graphite-objects" in capsys.readouterr().err


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_each_bundled_model_carries_its_card_and_the_card_its_facts(name):
    from pathlib import Path

    from graphite_features.weights import parse_card

    model, metadata = load_weights(name)
    card = (Path(__file__).resolve().parents[1] / "docs" / "models" / f"{name}.md").read_text(encoding="utf-8")
    assert metadata["card"] == card, f"docs/models/{name}.md differs from the card inside the file: graphite train package it"
    fields = parse_card(card)
    assert metadata["model"] == fields and fields["name"] == name
    settings = settings_from_metadata(metadata)
    params = sum(p.numel() for p in model.parameters())
    for fact in (f"{settings.patch_radius_voxels:g} voxels", f"{settings.patch_size} ", f"{params:,} parameters",
                 state_dict_checksum(model.state_dict()), f"# {name} {fields['version']}", fields["recipe"]):
        assert fact in card, fact


def test_a_card_needs_its_front_matter():
    from graphite_features.weights import parse_card

    good = "---\nname: x\nversion: 1\nsummary: s\nuse_for: u\ninputs: i\ntrained_on: t\nrecipe: r\nheadline: h\n---\n# x 1\n"
    assert parse_card(good)["use_for"] == "u"
    for bad, message in ((good.replace("---\n", "", 1), "starts with front matter"), (good.replace("recipe: r\n", ""), "lacks"),
                         (good.replace("inputs: i", "inputs i"), "expected 'key: value'")):
        with pytest.raises(InvalidArgumentError, match=message):
            parse_card(bad)
