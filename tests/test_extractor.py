"""GraphiteExtractor.compute: shapes, invariances, input types, determinism."""

import numpy as np
import open3d as o3d
import pytest
import torch
import trimesh
from conftest import rigid
from scipy.spatial import cKDTree

import graphite_features as gf
from graphite_features.errors import InvalidArgumentError, InvalidPointCloudError
from graphite_features.network import GraphConfig, GraphiteNet
from graphite_features.patches import canonical_node_features, gather_patches


def test_shapes_dtypes_and_ranges(object_extractor, duck_cloud):
    out = object_extractor.compute(duck_cloud)
    keypoints, descriptors, scores = out
    assert keypoints.shape == (150, 3) and keypoints.dtype == np.float64
    assert descriptors.shape == (150, 32) and descriptors.dtype == np.float32
    assert scores.shape == (150,) and scores.dtype == np.float32
    assert out.seeds.shape == (150,) and out.seeds.dtype == np.int64
    np.testing.assert_allclose(np.linalg.norm(descriptors, axis=1), 1.0, atol=1e-5)
    assert ((scores >= 0) & (scores <= 1)).all()
    # keypoints are points of the cloud, inside their own patch
    np.testing.assert_array_equal(keypoints, duck_cloud[out.keypoint_indices, :3])
    assert (np.linalg.norm(keypoints - duck_cloud[out.seeds, :3], axis=1) <= 0.3 + 1e-9).all()
    # descriptors are not all the same (a network that ignores its input would pass the checks above)
    assert np.linalg.norm(descriptors - descriptors.mean(0), axis=1).mean() > 1e-3


def test_permutation_invariance(object_extractor, duck_cloud):
    a = object_extractor.compute(duck_cloud)
    perm = np.random.default_rng(0).permutation(len(duck_cloud))
    inverse = np.argsort(perm)
    b = object_extractor.compute(duck_cloud[perm], seeds=inverse[a.seeds])
    np.testing.assert_allclose(b.descriptors, a.descriptors, atol=1e-6)
    np.testing.assert_allclose(b.keypoints, a.keypoints, atol=1e-12)
    np.testing.assert_allclose(b.scores, a.scores, atol=1e-6)


def test_rigid_motion_invariance(object_extractor, duck_cloud):
    """Descriptors agree to 1e-5 under a rigid motion, keypoints move with the cloud.

    Tolerance: the canonical features are computed in float64 relative to the seed and only then
    rounded to float32, so a rigid motion changes them by ~1e-7; the network's float32 arithmetic
    keeps that far below 1e-5. Exceptions would be patches whose LRF is ambiguous (equal
    eigenvalues or an exactly tied sign vote), which real sampled surfaces do not produce.
    """
    T = rigid()
    a = object_extractor.compute(duck_cloud)
    moved = np.hstack([duck_cloud[:, :3] @ T[:3, :3].T + T[:3, 3], duck_cloud[:, 3:] @ T[:3, :3].T])
    b = object_extractor.compute(moved, seeds=a.seeds)
    np.testing.assert_allclose(b.descriptors, a.descriptors, atol=1e-5)
    np.testing.assert_allclose(b.keypoints, a.keypoints @ T[:3, :3].T + T[:3, 3], atol=1e-9)
    np.testing.assert_array_equal(b.keypoint_indices, a.keypoint_indices)


def test_every_input_type_gives_the_same_result(object_extractor, duck_cloud, tmp_path):
    seeds = np.arange(0, 3000, 60)
    ref = object_extractor.compute(duck_cloud, seeds=seeds)
    pts, nrm = duck_cloud[:, :3], duck_cloud[:, 3:]
    legacy = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    legacy.normals = o3d.utility.Vector3dVector(nrm)
    tensor = o3d.t.geometry.PointCloud.from_legacy(legacy)
    np.save(tmp_path / "c.npy", duck_cloud)
    o3d.io.write_point_cloud(str(tmp_path / "c.ply"), legacy)
    o3d.io.write_point_cloud(str(tmp_path / "c.pcd"), legacy)
    inputs = {
        "legacy": legacy, "tensor": tensor, "float32 array": duck_cloud.astype(np.float32),
        "torch": torch.from_numpy(duck_cloud), "npy": tmp_path / "c.npy", "ply": str(tmp_path / "c.ply"),
        "pcd": tmp_path / "c.pcd",
    }
    for name, data in inputs.items():
        out = object_extractor.compute(data, seeds=seeds)
        tol = 1e-4 if name in ("float32 array", "tensor", "pcd") else 1e-6  # these hold float32 coordinates
        np.testing.assert_allclose(out.descriptors, ref.descriptors, atol=tol, err_msg=name)
    # Without normals (xyz array, trimesh.PointCloud, .xyz file) all estimate the same normals.
    np.savetxt(tmp_path / "c.xyz", pts)
    no_normals = [pts, trimesh.PointCloud(pts), tmp_path / "c.xyz"]
    outs = [object_extractor.compute(d, seeds=seeds).descriptors for d in no_normals]
    for o in outs[1:]:
        np.testing.assert_allclose(o, outs[0], atol=1e-5)


def test_trimesh_mesh_input_is_sampled(object_extractor, duck_cloud):
    mesh = trimesh.creation.box(extents=(1, 1, 1))
    with pytest.warns(gf.GraphiteWarning, match="too dense for patch_radius=0.3"):  # the sampled mesh is dense
        out = object_extractor.compute(mesh, seeds=20)
    assert out.descriptors.shape == (20, 32)
    assert np.abs(np.abs(out.keypoints).max(axis=1) - 0.5).max() < 1e-9  # keypoints lie on the box surface


def test_caller_data_is_not_modified(object_extractor, duck_cloud):
    pts = duck_cloud[:, :3].copy()
    legacy = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    object_extractor.compute(legacy, seeds=10)
    assert not legacy.has_normals(), "normals must be estimated on a copy"
    arr = duck_cloud.copy()
    object_extractor.compute(arr, seeds=10)
    np.testing.assert_array_equal(arr, duck_cloud)


def test_deterministic_and_batch_independent(random_net, duck_cloud):
    a = gf.GraphiteExtractor(weights=random_net, patch_radius=0.3, patch_size=128, num_seeds=100, batch_size=7).compute(duck_cloud)
    b = gf.GraphiteExtractor(weights=random_net, patch_radius=0.3, patch_size=128, num_seeds=100, batch_size=512).compute(duck_cloud)
    np.testing.assert_array_equal(a.seeds, b.seeds)
    np.testing.assert_allclose(a.descriptors, b.descriptors, atol=1e-6)
    c = gf.GraphiteExtractor(weights=random_net, patch_radius=0.3, patch_size=128, num_seeds=100, batch_size=7).compute(duck_cloud)
    np.testing.assert_array_equal(a.descriptors, c.descriptors)


def test_default_batch_size_is_the_cpu_one_and_follows_replace(random_net, duck_cloud):
    from graphite_features.config import CPU_BATCH_SIZE

    ext = gf.GraphiteExtractor(weights=random_net, patch_radius=0.3, num_seeds=300)
    assert ext.batch_size == CPU_BATCH_SIZE and ext.options.batch_size is None
    assert "batch_size=512" in repr(ext.replace(batch_size=512))  # the repr names the options changed from their defaults
    fixed = ext.replace(batch_size=512)
    assert fixed.batch_size == 512 and fixed.replace(batch_size=None).batch_size == CPU_BATCH_SIZE
    # 300 patches are three batches by default and one at 512: the same descriptors
    np.testing.assert_allclose(ext.compute(duck_cloud).descriptors, fixed.compute(duck_cloud).descriptors, atol=1e-6)


def test_descriptors_only_path_gives_the_same_descriptors(object_extractor, duck_cloud):
    full = object_extractor.compute(duck_cloud, seeds=60)
    only = object_extractor.compute_descriptors(duck_cloud, seeds=60)
    np.testing.assert_array_equal(only, full.descriptors)
    ps = object_extractor.prepare(duck_cloud)
    lean = object_extractor.describe(ps, full.seeds, keypoints=False)
    assert lean.keypoints is None and lean.scores is None and lean.keypoint_indices is None
    np.testing.assert_array_equal(lean.seeds, full.seeds)
    np.testing.assert_array_equal(lean.descriptors, full.descriptors)


def test_knn_patches_and_tiny_patches(random_net, duck_cloud):
    ext = gf.GraphiteExtractor(weights=random_net, patch_radius="knn", patch_size=32)
    assert ext.compute(duck_cloud, seeds=10).descriptors.shape == (10, 32)
    tiny = gf.GraphiteExtractor(weights=random_net, patch_radius=1e-6, patch_size=32)  # every patch is the seed alone
    with pytest.warns(gf.GraphiteWarning):
        out = tiny.compute(duck_cloud, seeds=10)
    np.testing.assert_array_equal(out.keypoint_indices, out.seeds)
    assert np.isfinite(out.descriptors).all()


@pytest.mark.parametrize("bad,match", [
    (np.zeros((0, 3)), "at least 16 points"),
    (np.zeros((5, 3)), "at least 16 points"),
    (np.zeros((100, 3)), "identical"),
    (np.full((100, 3), np.nan), "NaN or inf"),
    (np.zeros((100, 4)), r"\(N, 3\) or \(N, 6\)"),
    (np.zeros((100, 3), dtype=object), "numeric dtype"),
    ("no/such/file.ply", "does not exist"),
    ({"points": 1}, "must be an open3d PointCloud"),
])
def test_bad_inputs_raise_clear_errors(object_extractor, bad, match):
    with pytest.raises(InvalidPointCloudError, match=match):
        object_extractor.compute(bad)


def test_bad_constructor_arguments(random_net):
    for kwargs, match in [({"patch_radius": 0}, "patch_radius"), ({"patch_radius": -1.0}, "patch_radius"),
                          ({"patch_size": 1}, "patch_size"), ({"batch_size": 0}, "batch_size"),
                          ({"device": "tpu"}, "device"), ({"seed_method": "grid"}, "seed_method")]:
        with pytest.raises(InvalidArgumentError, match=match):
            gf.GraphiteExtractor(weights=random_net, **kwargs)


def test_replace_keeps_the_network_and_validates_like_the_constructor(random_net):
    ext = gf.GraphiteExtractor(weights=random_net, patch_radius=0.3, num_seeds=10)
    new = ext.replace(patch_radius="knn", num_seeds=20)
    assert new.model is ext.model and new.metadata is ext.metadata
    assert (new.patch_radius, new.options.num_seeds, ext.patch_radius, ext.options.num_seeds) == ("knn", 20, 0.3, 10)
    assert new.patch_radius == "knn" and new.patch_size == ext.patch_size
    with pytest.raises(InvalidArgumentError, match="unknown extractor options"):
        ext.replace(radius=0.2)
    with pytest.raises(InvalidArgumentError, match="seed_method"):
        ext.replace(seed_method="grid")
    with pytest.raises(InvalidArgumentError, match="patch_radius"):
        ext.replace(patch_radius=-1.0)


def test_axial_networks_ignore_the_frames_x_axis(duck_cloud):
    """An "axial" network's outputs do not change when every patch frame turns about its z axis."""
    from graphite_features.network import azimuth_invariant_features

    torch.manual_seed(0)
    axial = GraphiteNet(graph=GraphConfig(frame="axial", sampling="spread")).eval()
    toldi = GraphiteNet(graph=GraphConfig(frame="toldi", sampling="spread")).eval()
    toldi.load_state_dict(axial.state_dict())
    pts, nrm = duck_cloud[:, :3], duck_cloud[:, 3:]
    patches = gather_patches(cKDTree(pts), pts, np.arange(0, 3000, 100), 0.3, 225, sampling="spread")
    feats = torch.from_numpy(canonical_node_features(pts, nrm, patches, "axial", np.array([0.5, -2.0, 1.0]))[0])
    mask = torch.from_numpy(patches.mask)
    turn = torch.linalg.matrix_exp(torch.tensor([[0.0, -1.0], [1.0, 0.0]]) * torch.rand(len(feats), 1, 1) * 6.3)
    turned = feats.clone()
    turned[..., 0:2] = torch.einsum("sij,spj->spi", turn, feats[..., 0:2])
    turned[..., 3:5] = torch.einsum("sij,spj->spi", turn, feats[..., 3:5])
    np.testing.assert_allclose(azimuth_invariant_features(turned), azimuth_invariant_features(feats), atol=1e-5)
    a, b = axial.forward_patches(feats, mask), axial.forward_patches(turned, mask)
    np.testing.assert_allclose(b.descriptors.detach(), a.descriptors.detach(), atol=1e-5)
    np.testing.assert_allclose(b.values.detach(), a.values.detach(), atol=1e-5)
    c, d = toldi.forward_patches(feats, mask), toldi.forward_patches(turned, mask)
    assert (c.descriptors - d.descriptors).abs().max() > 1e-3  # a "toldi" network reads x
    ext = gf.GraphiteExtractor(weights=axial, patch_radius=0.3, num_seeds=30, viewpoint=(0.5, -2.0, 1.0))
    _, desc, _ = ext.compute(duck_cloud)
    assert desc.shape == (30, 32) and np.isfinite(desc).all()


def test_viewpoint_moves_with_the_cloud_and_bad_viewpoints_are_refused(duck_cloud):
    torch.manual_seed(0)
    net = GraphiteNet(graph=GraphConfig(frame="toldi"))
    viewpoint = np.array([0.5, -2.0, 1.0])
    T = rigid()
    moved = np.hstack([duck_cloud[:, :3] @ T[:3, :3].T + T[:3, 3], duck_cloud[:, 3:] @ T[:3, :3].T])
    a = gf.GraphiteExtractor(weights=net, patch_radius=0.3, num_seeds=40, viewpoint=viewpoint).compute(duck_cloud)
    b = gf.GraphiteExtractor(weights=net, patch_radius=0.3, viewpoint=viewpoint @ T[:3, :3].T + T[:3, 3]).compute(moved, seeds=a.seeds)
    np.testing.assert_allclose(b.descriptors, a.descriptors, atol=1e-5)
    c = gf.GraphiteExtractor(weights=net, patch_radius=0.3, viewpoint=-viewpoint).compute(duck_cloud, seeds=a.seeds)
    assert np.abs(c.descriptors - a.descriptors).max() > 1e-3  # the sensor's side changes the frames
    for bad in ((0, 0), (0, 0, np.nan), "origin", [[0, 0, 0]]):
        with pytest.raises(InvalidArgumentError, match="viewpoint"):
            gf.GraphiteExtractor(weights=net, viewpoint=bad)
