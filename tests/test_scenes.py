"""The scan-like generator: poses and overlap, the sensor noise model, determinism, the cache, the stage."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh
from conftest import data_path
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from graphite_features.errors import InvalidArgumentError
from graphite_train.flatness import patch_thickness
from graphite_train.scenes import ScanDataConfig, ScanStage, dataset, load_or_build_scan_set
from graphite_train.scenes.camera import Intrinsics, look_at
from graphite_train.scenes.fragments import relative_pose, room_fragments
from graphite_train.scenes.layout import make_room
from graphite_train.scenes.noise import DepthNoise
from graphite_train.scenes.pairs import overlap_ratio, pair_patches, transform
from graphite_train.scenes.render import DepthRenderer
from graphite_train.scenes.stage import not_negative_mask, turn_about_z

TINY = Intrinsics(width=80, height=60)


@pytest.fixture(scope="module")
def clean_room():
    """A room and noise-free fragments of it (ideal depth, TSDF, 2.5 cm voxels)."""
    rng = np.random.default_rng(5)
    room = make_room(rng, furniture=(3, 5), clutter=(4, 8))
    frags = room_fragments(room, rng, num_fragments=5, frames=3, intrinsics=TINY, noise=None)
    return room, frags


def test_render_gives_z_depth_of_a_wall():
    wall = trimesh.creation.box(extents=(20, 0.1, 20)).apply_translation((0, 3.05, 0))
    E = look_at(np.zeros(3), np.array([0.0, 1.0, 0.0]))
    depth, cos = DepthRenderer(wall).render(Intrinsics(80, 60, 70.0), E)
    # z-depth (not range along the ray) is the same everywhere on a fronto-parallel wall
    assert np.allclose(depth, 3.0, atol=1e-4)
    assert cos.min() < 0.85 and np.isclose(cos.max(), 1.0, atol=0.01)  # rays at the image border are oblique


def test_fragments_lie_on_the_scene_at_their_poses(clean_room):
    room, frags = clean_room
    renderer = DepthRenderer(room.mesh)
    assert len(frags) >= 3
    for f in frags:
        d = renderer.distance(transform(f.pose, f.points))
        assert np.median(d) < 0.005 and np.quantile(d, 0.95) < 0.015
        assert np.allclose(np.linalg.norm(f.normals, axis=1), 1.0)


def test_overlap_from_poses_matches_the_points(clean_room):
    _, frags = clean_room
    checked = 0
    for i in range(len(frags)):
        for j in range(i + 1, len(frags)):
            ref, src = frags[i], frags[j]
            r = overlap_ratio(ref, src)
            # the same share computed in the room's frame, from each fragment's own pose
            d, _ = cKDTree(transform(ref.pose, ref.points)).query(transform(src.pose, src.points))
            assert r == pytest.approx(float((d <= 0.0375).mean()), abs=2e-3)
            if r > 0.2:
                checked += 1
                # overlapping points coincide with the other fragment's surface, not merely within the radius
                assert np.median(d[d <= 0.0375]) < 0.012
                wrong = np.eye(4)
                wrong[:3, :3] = Rotation.from_euler("z", 10, degrees=True).as_matrix()
                assert overlap_ratio(ref, src, relative_pose(ref, src) @ wrong) < 0.7 * r
    assert checked >= 1


def test_pair_patches_are_centred_on_true_correspondences(clean_room):
    _, frags = clean_room
    ref, src = frags[0], frags[1]
    if overlap_ratio(ref, src) < 0.1:
        ref, src = frags[1], frags[2]
    pp = pair_patches(ref, src, np.random.default_rng(0), count=16, radius=0.2, patch_size=64)
    assert pp is not None
    # the anchor's own seed (slot 0) maps within a voxel of the positive's seed
    assert np.linalg.norm(pp.anchor_xyz[:, 0] * 0.2, axis=1).max() < 0.025
    assert np.all(pp.positive_xyz[:, 0] == 0)


def test_noise_std_grows_with_depth_as_specified():
    model = DepthNoise(subpixel=0, random_drop=0.0)
    rng = np.random.default_rng(0)
    for z in (0.8, 2.0, 3.5):
        depth = np.full((200, 200), z, dtype=np.float32)
        out = model.apply(depth, np.ones_like(depth), rng)
        kept = out[out > 0]
        assert len(kept) > 0.99 * depth.size
        assert kept.std() == pytest.approx(model.sigma(z), rel=0.05)
        assert abs(kept.mean() - z) < 3 * model.sigma(z) / np.sqrt(len(kept)) + 1e-6
    assert model.sigma(3.5) > 5 * model.sigma(0.8)


def test_noise_quantises_in_disparity_steps():
    model = DepthNoise(sigma_a=0.0, sigma_b=0.0, random_drop=0.0, edge_drop=0.0)
    depth = np.linspace(1.0, 3.0, 4000, dtype=np.float32).reshape(40, 100)
    out = model.apply(depth, np.ones_like(depth), np.random.default_rng(0)).astype(np.float64)
    c = model.disparity_constant * model.subpixel
    steps = c / out
    assert np.allclose(steps, np.round(steps), atol=1e-3)
    levels = np.unique(out[(out > 1.95) & (out < 2.05)])
    assert np.allclose(np.diff(levels), 2.0**2 / c, rtol=0.1)  # the depth step grows as z^2
    assert np.abs(out - depth).max() <= 3.0**2 / c  # never more than one step away


def test_noise_drops_grazing_returns_and_depth_edges():
    model = DepthNoise(random_drop=0.0, edge_drop=1.0)
    rng = np.random.default_rng(0)
    depth = np.full((100, 100), 2.0, dtype=np.float32)
    for angle, expected in ((50, 0.0), (79, 0.5), (86, 0.89)):
        cos = np.full_like(depth, np.cos(np.radians(angle)))
        dropped = (model.apply(depth, cos, rng) == 0).mean()
        assert dropped == pytest.approx(expected, abs=0.03)
    step = depth.copy()
    step[:, 50:] = 3.0
    out = model.apply(step, np.ones_like(step), rng)
    assert (out[:, 48:52] == 0).all()  # within one pixel of the edge, on both sides
    assert (out[:, :47] > 0).all() and (out[:, 53:] > 0).all()


@pytest.mark.slow
def test_generator_is_deterministic_and_seeded():
    cfg = ScanDataConfig.tiny()
    mesh_dir = data_path("meshes")
    a = dataset.build_scan_set(cfg, 3, mesh_dir)
    b = dataset.build_scan_set(cfg, 3, mesh_dir)
    c = dataset.build_scan_set(cfg, 4, mesh_dir)
    assert len(a) >= 8
    for name, arr in a.arrays().items():
        assert arr.tobytes() == getattr(b, name).tobytes(), name
    assert len(a) != len(c) or a.anchor_feats.tobytes() != c.anchor_feats.tobytes()


def test_cache_is_used(tmp_path, monkeypatch):
    cfg = ScanDataConfig.tiny(num_scenes=1)
    first = load_or_build_scan_set(cfg, 0, tmp_path)
    assert len(list(tmp_path.glob("scan-*.npz"))) == 1

    def no_build(*args, **kwargs):
        raise AssertionError("the cached set was rebuilt")

    monkeypatch.setattr(dataset, "build_scan_set", no_build)
    again = load_or_build_scan_set(cfg, 0, tmp_path)
    assert again.anchor_feats.tobytes() == first.anchor_feats.tobytes()
    with pytest.raises(AssertionError, match="rebuilt"):
        load_or_build_scan_set(cfg, 1, tmp_path)  # another seed is another cache entry


def test_not_negative_mask_excludes_near_positives_of_the_same_room():
    scene = np.array([0, 0, 0, 1])
    seeds = np.array([[0, 0, 0], [0.1, 0, 0], [2, 0, 0], [0, 0, 0]], dtype=np.float32)
    m = not_negative_mask(scene, seeds, np.full(4, 0.2, dtype=np.float32), 1.5)
    assert m[0, 1] and m[1, 0] and not m[0, 2] and not m[0, 3] and m.diagonal().all()
    assert not not_negative_mask(scene, seeds, np.full(4, 0.2, dtype=np.float32), 0.0)[0, 1]


def test_scan_stage_loss_trains_descriptors_and_values(tmp_path, random_net):
    stage = ScanStage(steps=2, data=ScanDataConfig.tiny(num_scenes=1), batch_size=8)
    stage.prepare(0, tmp_path, progress=False)
    model = type(random_net)(random_net.config, random_net.graph_config)
    model.load_state_dict(random_net.state_dict())
    loss, parts = stage.loss(model.train(), np.random.default_rng(0), torch.device("cpu"))
    assert torch.isfinite(loss) and set(parts) == {"L_D", "L_Vt"}
    loss.backward()
    assert model.trunk[0].lins[0].weight.grad.abs().sum() > 0
    assert model.keypoint[-1].lins[0].weight.grad.abs().sum() > 0


def test_scan_stage_runs_in_the_trainer(tmp_path):
    from graphite_features.weights import load_weights
    from graphite_train import TrainConfig, Trainer

    stage = ScanStage(steps=3, data=ScanDataConfig.tiny(num_scenes=1), batch_size=8)
    out = tmp_path / "scan.pt"
    Trainer([stage], TrainConfig.quick(seed=0), device="cpu", progress=False).run(out, cache_dir=tmp_path)
    _, metadata = load_weights(out)
    assert metadata["scan_data"]["patch_pairs"] == len(stage.dataset)
    assert set(metadata["final_losses"]) == {"L_D", "L_Vt"}


def test_voxelise_keeps_one_input_point_per_voxel():
    from graphite_train.scenes.fusion import voxelise

    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(0, 1, (5000, 2)), np.zeros(5000)]
    down, normals = voxelise(pts, np.random.default_rng(1), 0.1)
    cells = np.floor(down / 0.1).astype(int)
    assert len(np.unique(cells, axis=0)) == len(down) == 100
    assert cKDTree(pts).query(down)[0].max() == 0.0  # members of the input, not centroids
    assert np.allclose(np.abs(normals[:, 2]), 1.0)


def test_toldi_pair_patches_face_the_first_camera(clean_room):
    """Fragments are in their first camera's frame: with the "toldi" rule every patch's z faces the origin."""
    _, frags = clean_room
    ref, src = frags[0], frags[1]
    if overlap_ratio(ref, src) < 0.1:
        ref, src = frags[1], frags[2]
    pp = pair_patches(ref, src, np.random.default_rng(0), count=16, radius=0.2, patch_size=64, frame="toldi")
    for arrays, frag in ((pp.anchor, src), (pp.positive, ref)):
        seeds = frag.points[arrays.index[:, 0]]
        assert (np.einsum("si,si->s", arrays.frames[:, :, 2], -seeds) >= 0).all()


def test_scan_stage_refuses_a_network_with_another_frame(tmp_path, random_net):
    stage = ScanStage(steps=1, data=ScanDataConfig.tiny(num_scenes=1, frame="toldi"), batch_size=8)
    stage.prepare(0, tmp_path, progress=False)
    with pytest.raises(RuntimeError, match="frame"):
        stage.loss(random_net, np.random.default_rng(0), torch.device("cpu"))


def test_turn_about_z_is_the_feature_change_of_a_frame_turned_about_z():
    rng = np.random.default_rng(0)
    xyz, nrm = rng.normal(size=(3, 20, 3)), rng.normal(size=(3, 20, 3))
    feats = np.concatenate([xyz, nrm], axis=2).astype(np.float32)
    feats[:, 15:] = 0.0  # masked slots
    angles = np.array([0.3, -2.0, np.pi])
    turned = turn_about_z(feats, angles)
    for k, a in enumerate(angles):
        r = Rotation.from_rotvec([0.0, 0.0, a]).as_matrix()
        expected = np.concatenate([xyz[k] @ r.T, nrm[k] @ r.T], axis=1)
        np.testing.assert_allclose(turned[k, :15], expected[:15], atol=1e-5)
    assert not turned[:, 15:].any()
    np.testing.assert_array_equal(turned[..., [2, 5]], feats[..., [2, 5]])
    np.testing.assert_allclose(turn_about_z(feats, np.zeros(3)), feats)


def test_scan_stage_frame_jitter_changes_the_loss_repeatably(tmp_path, random_net):
    plain = ScanStage(steps=1, data=ScanDataConfig.tiny(num_scenes=1), batch_size=8)
    plain.prepare(0, tmp_path, progress=False)
    jittered = ScanStage(steps=1, data=plain.data, batch_size=8, frame_jitter_deg=30.0, dataset=plain.dataset)
    losses = [float(s.loss(random_net, np.random.default_rng(0), torch.device("cpu"))[1]["L_D"]) for s in (plain, jittered)]
    assert losses[0] != pytest.approx(losses[1], abs=1e-6)
    again = float(jittered.loss(random_net, np.random.default_rng(0), torch.device("cpu"))[1]["L_D"])
    assert again == pytest.approx(losses[1], abs=1e-7)  # repeatable for a seed
    with pytest.raises(InvalidArgumentError, match="frame_jitter_deg"):
        ScanStage(steps=1, frame_jitter_deg=-5.0)


def test_scan_stage_flat_rule_leaves_flat_pairs_out_as_anchors(tmp_path, random_net):
    plain = ScanStage(steps=1, data=ScanDataConfig.tiny(num_scenes=1), batch_size=8)
    plain.prepare(0, tmp_path, progress=False)
    d = plain.dataset
    thick = np.minimum(patch_thickness(d.anchor_feats, d.anchor_mask), patch_thickness(d.pos_feats, d.pos_mask))
    cut = float(np.median(thick))
    flat = ScanStage(steps=1, data=plain.data, batch_size=8, flat_thickness=cut, dataset=d)
    flat.prepare(0, tmp_path, progress=False)
    np.testing.assert_array_equal(flat.flat_pairs(), thick < cut)
    assert 0 < flat.metadata["flat_pair_fraction"] < 1
    cpu, seed = torch.device("cpu"), np.random.default_rng
    assert flat.loss(random_net, seed(0), cpu)[1]["L_D"] != pytest.approx(plain.loss(random_net, seed(0), cpu)[1]["L_D"], abs=1e-6)
    everything = ScanStage(steps=1, data=plain.data, batch_size=8, flat_thickness=0.999, dataset=d)
    assert everything.loss(random_net, seed(0), cpu)[1]["L_D"] == 0.0  # every tiny patch is thinner than a radius
    for bad in (-0.1, 1.0, float("nan")):
        with pytest.raises(InvalidArgumentError, match="flat_thickness"):
            ScanStage(steps=1, flat_thickness=bad)


def test_tracking_drift_is_a_rigid_random_walk_of_the_given_step():
    from graphite_train.scenes.fragments import tracking_drift

    D = tracking_drift(np.random.default_rng(0), 2001, 0.002, 0.1)
    assert np.array_equal(D[0], np.eye(4))
    R = D[:, :3, :3]
    assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-9) and np.allclose(np.linalg.det(R), 1.0)
    steps = D[1:] @ np.linalg.inv(D[:-1])  # the motion added at each frame
    assert steps[:, :3, 3].std(axis=0) == pytest.approx([0.002] * 3, rel=0.1)
    assert np.degrees(Rotation.from_matrix(steps[:, :3, :3]).as_rotvec()).std(axis=0) == pytest.approx([0.1] * 3, rel=0.1)
    assert np.allclose(tracking_drift(np.random.default_rng(0), 5, 0.0, 0.0), np.eye(4))


@pytest.mark.slow
def test_drifted_fusion_keeps_the_poses_and_blurs_the_surface(clean_room):
    room = clean_room[0]
    kwargs = dict(num_fragments=3, frames=4, intrinsics=TINY, noise=None)
    exact = room_fragments(room, np.random.default_rng(7), **kwargs)
    drifted = room_fragments(room, np.random.default_rng(7), drift=(0.004, 0.3), **kwargs)
    again = room_fragments(room, np.random.default_rng(7), drift=(0.004, 0.3), **kwargs)
    assert len(exact) == len(drifted) >= 2
    renderer = DepthRenderer(room.mesh)
    off_exact, off_drifted = [], []
    for e, d, a in zip(exact, drifted, again):
        assert np.array_equal(e.pose, d.pose)  # the fragment frame is the first camera, exactly
        assert np.array_equal(d.points, a.points)  # deterministic from the seed
        off_exact.append(renderer.distance(transform(e.pose, e.points)))
        off_drifted.append(renderer.distance(transform(d.pose, d.points)))
    off_exact, off_drifted = np.concatenate(off_exact), np.concatenate(off_drifted)
    assert np.quantile(off_drifted, 0.9) > 1.5 * np.quantile(off_exact, 0.9)
    assert np.median(off_drifted) < 0.02  # blurred by the drift, still on the scene


def test_scan_data_config_refuses_bad_generator_settings():
    for bad, message in ((dict(drift=(-0.001, 0.0)), "drift"), (dict(drift=(0.0, float("nan"))), "drift"),
                         (dict(clutter=(10, 5)), "clutter"), (dict(furniture=(-1, 3)), "furniture"),
                         (dict(frames_per_fragment=0), "frames_per_fragment"), (dict(depth_bias=(0.004, 0.002)), "depth_bias"),
                         (dict(depth_bias=(0.0, float("inf"))), "depth_bias"), (dict(width=8), "depth image"),
                         (dict(room_kinds=()), "room_kinds"), (dict(room_kinds=("kitchen", "garage")), "room_kinds")):
        with pytest.raises(ValueError, match=message):
            ScanDataConfig(**bad)


def test_room_clutter_counts_set_how_full_the_room_is():
    sparse = make_room(np.random.default_rng(2), furniture=(2, 2), clutter=(0, 0))
    full = make_room(np.random.default_rng(2), furniture=(2, 2), clutter=(60, 60))
    assert len(full.mesh.faces) > len(sparse.mesh.faces) + 60 * 12  # at least a box's 12 triangles per object
    assert np.array_equal(full.size, sparse.size)


def test_room_kinds_furnish_rooms_their_own_way():
    from graphite_train.scenes.layout import ROOM_KINDS, bookshelf

    for kind, mix in ROOM_KINDS.items():
        assert abs(sum(mix.values()) - 1.0) < 1e-9, kind
    rooms = {kind: make_room(np.random.default_rng(5), furniture=(10, 10), clutter=(0, 0), kind=kind) for kind in ROOM_KINDS}
    assert all(np.array_equal(r.size, rooms["mixed"].size) for r in rooms.values())  # same walls, other furniture
    faces = {kind: len(r.mesh.faces) for kind, r in rooms.items()}
    assert len(set(faces.values())) == len(faces)
    for kind, room in rooms.items():  # every piece inside the room's height, on or above the floor slab
        assert room.mesh.bounds[0, 2] >= -0.1 - 1e-9 and room.mesh.bounds[1, 2] <= room.size[2] + 0.1 + 1e-9, kind
    parts, top, ext = bookshelf(np.random.default_rng(0))
    assert len(parts) > 3 + 4 + 10  # sides, back, shelves and rows of books
    assert top > 0.9 and ext.shape == (2,)
    with pytest.raises(KeyError):
        make_room(np.random.default_rng(0), kind="garage")


def test_room_kinds_are_taken_in_turn_and_keep_the_default_sets_names(tmp_path, monkeypatch):
    from graphite_train.scenes import dataset
    from graphite_train.scenes.dataset import cache_path

    kinds_built = []
    monkeypatch.setattr(dataset, "make_room", lambda rng, meshes, kind, **kw: kinds_built.append(kind) or make_room(
        rng, meshes, kind=kind, furniture=(0, 0), clutter=(0, 0)))
    monkeypatch.setattr(dataset, "room_fragments", lambda *a, **kw: [])  # no rendering: only the kinds are under test
    with pytest.raises(RuntimeError, match="no patch pairs"):
        dataset.build_scan_set(ScanDataConfig.tiny(num_scenes=3, room_kinds=("kitchen", "office")), seed=0)
    assert kinds_built == ["kitchen", "office", "kitchen"]

    default = ScanDataConfig.tiny()
    assert cache_path(default, 0, tmp_path, []) == cache_path(ScanDataConfig.tiny(room_kinds=("mixed",)), 0, tmp_path, [])
    kinds = ScanDataConfig.tiny(room_kinds=("kitchen", "office"))
    assert cache_path(kinds, 0, tmp_path, []) != cache_path(default, 0, tmp_path, [])


def test_fusion_skips_frames_without_returns():
    from graphite_train.scenes.fusion import fuse_frames

    wall = trimesh.creation.box(extents=(20, 0.1, 20)).apply_translation((0, 2.093, 0))  # surface off the TSDF grid
    E = np.stack([look_at(np.array([x, 0.0, 0.0]), np.array([x, 1.0, 0.0])) for x in (0.0, 0.1, 0.2)])
    depths = [DepthRenderer(wall).render(TINY, e)[0] for e in E[:2]]
    empty = np.zeros_like(depths[0])
    both = fuse_frames(depths, E[:2], TINY)
    assert len(both) > 100
    assert np.array_equal(fuse_frames([depths[0], empty, depths[1]], E[[0, 2, 1]], TINY), both)
    assert len(fuse_frames([empty, empty], E[:2], TINY)) == 0


def test_depth_bias_field_is_smooth_with_unit_spread():
    model = DepthNoise(bias_sd=0.004, bias_cells=4)
    field = model.bias_field((120, 160), np.random.default_rng(0))
    assert field.shape == (120, 160)
    assert abs(field.mean()) < 1e-9 and field.std() == pytest.approx(1.0)
    step = np.abs(np.diff(field, axis=1)).mean()
    assert step < 0.1 * np.abs(field - field.mean()).mean()  # neighbours nearly equal: low frequency
    other = model.bias_field((120, 160), np.random.default_rng(1))
    assert abs(np.corrcoef(field.ravel(), other.ravel())[0, 1]) < 0.5


def test_depth_bias_scales_depth_before_the_noise():
    model = DepthNoise(sigma_a=0.0, sigma_b=0.0, subpixel=0, random_drop=0.0, edge_drop=0.0, bias_sd=0.004)
    depth = np.full((60, 80), 2.0, dtype=np.float32)
    bias = model.bias_sd * model.bias_field(depth.shape, np.random.default_rng(3))
    out = model.apply(depth, np.ones_like(depth), np.random.default_rng(0), bias=bias)
    assert np.allclose(out, 2.0 * (1.0 + bias), atol=1e-6)
    assert np.array_equal(model.apply(depth, np.ones_like(depth), np.random.default_rng(0)), depth)


@pytest.mark.slow
def test_biased_fragments_are_seeded_and_leave_unbiased_ones_unchanged(clean_room):
    room, _ = clean_room
    plain = DepthNoise(random_drop=0.0)

    def frags(noise, seed=9):
        return room_fragments(room, np.random.default_rng(seed), num_fragments=3, frames=2, intrinsics=TINY, noise=noise)

    zero = frags(DepthNoise(random_drop=0.0, bias_sd=0.0))
    assert all(np.array_equal(a.points, b.points) for a, b in zip(zero, frags(plain)))
    biased, again = frags(DepthNoise(random_drop=0.0, bias_sd=0.01)), frags(DepthNoise(random_drop=0.0, bias_sd=0.01))
    assert all(np.array_equal(a.points, b.points) for a, b in zip(biased, again))
    renderer = DepthRenderer(room.mesh)
    off = [np.median(renderer.distance(transform(f.pose, f.points))) for f in biased]
    off_plain = [np.median(renderer.distance(transform(f.pose, f.points))) for f in zero]
    assert np.mean(off) > 1.5 * np.mean(off_plain)  # a 1 % bias moves surfaces by centimetres at 2-4 m
