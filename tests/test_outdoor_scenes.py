"""The outdoor generator's scenes: terrain, props and the scene kinds."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from graphite_train.outdoor import props
from graphite_train.outdoor.layout import SCENE_KINDS, make_scene
from graphite_train.outdoor.shapes import frustum, scatter_facets
from graphite_train.outdoor.terrain import make_terrain


def test_terrain_is_a_gentle_height_field_of_the_asked_size():
    t = make_terrain(np.random.default_rng(0), 10.0, step=0.5, slope_deg=3.0, bumps=0.2, roughness=0.01)
    mesh = t.mesh()
    assert np.allclose(mesh.bounds[:, :2], [[-10, -10], [10, 10]])
    assert len(mesh.faces) == 2 * 40 * 40 and np.all(mesh.area_faces > 0)
    assert t.height_at(np.zeros(2)) == pytest.approx(0.0)  # the ground under the origin is z = 0
    # bilinear: exact at the nodes, the mean of two nodes halfway between them
    assert np.allclose(t.height_at(mesh.vertices[:, :2]), mesh.vertices[:, 2])
    a, b = mesh.vertices[0], mesh.vertices[1]
    assert t.height_at((a[:2] + b[:2]) / 2) == pytest.approx((a[2] + b[2]) / 2)
    slope = np.degrees(np.arccos(np.abs(mesh.face_normals[:, 2])))
    assert np.median(slope) < 8 and slope.max() < 30
    assert 0.1 < np.ptp(mesh.vertices[:, 2]) < 3.0


def test_frustum_and_facets():
    m = frustum((0, 0, 0), (1.0, 0.5, 3.0), 0.3, 0.1, sections=12)
    assert m.is_watertight and m.is_winding_consistent and m.volume > 0
    # the volume of a truncated cone of those radii
    h = np.linalg.norm([1.0, 0.5, 3.0])
    assert m.volume == pytest.approx(np.pi * h / 3 * (0.09 + 0.03 + 0.01), rel=0.06)
    rng = np.random.default_rng(0)
    f = scatter_facets(rng, rng.uniform(-1, 1, (500, 3)), (0.1, 0.2), quads=0.5)
    assert 500 < len(f.faces) < 1000 and not f.is_watertight
    assert np.all(f.area_faces > 0) and f.area_faces.max() < 0.2 ** 2
    normals = f.face_normals
    assert abs(normals[:, 2]).mean() == pytest.approx(0.5, abs=0.05)  # randomly oriented: |n_z| uniform on [0, 1]


#: Props and the number of open facet clouds (leaves) each has; every other part is a closed solid.
PROPS = {"tree": (props.tree, 1), "bush": (props.bush, 1), "ground_cover": (props.ground_cover, 1), "building": (props.building, 0),
         "garden_wall": (lambda rng: props.garden_wall(rng, 8.0), 0), "fence": (lambda rng: props.fence(rng, 8.0), 0),
         "pole": (props.pole, 0), "bench": (props.bench, 0), "picnic_table": (props.picnic_table, 0), "cafe_set": (props.cafe_set, 0),
         "vehicle": (props.vehicle, 0), "pavilion": (props.pavilion, 0), "boulder": (props.boulder, 0), "log": (props.log, 0)}


@pytest.mark.parametrize("name", list(PROPS))
def test_props_are_closed_solids_and_leaf_clouds(name):
    make, leaf_clouds = PROPS[name]
    for seed in range(3):
        prop = make(np.random.default_rng(seed))
        meshes = [trimesh.Trimesh(v, f, process=False) for v, f, _ in prop.parts]
        open_parts = [m for m in meshes if not m.is_watertight]
        assert len(open_parts) == leaf_clouds, name
        assert all(m.is_winding_consistent and m.volume > 0 for m in meshes if m.is_watertight)
        assert all(np.isfinite(m.vertices).all() and (m.area_faces > 0).all() for m in meshes)
        assert all(0 <= r <= 1 for _, _, r in prop.parts)
        assert np.isfinite(prop.footprint).all() and (prop.footprint[:, 2] > 0).all()


def test_props_have_real_sizes():
    rng = np.random.default_rng(1)
    for _ in range(5):
        t = props.tree(rng, height=(6.0, 8.0))
        trunk = trimesh.Trimesh(*t.parts[0][:2])
        assert 6.0 <= trunk.bounds[1, 2] <= 8.0 and trunk.bounds[0, 2] < 0  # planted below the ground
        b = trimesh.util.concatenate([trimesh.Trimesh(v, f) for v, f, _ in props.building(rng).parts])
        assert 3.0 < b.bounds[1, 2] < 14.0 and 4.0 < np.ptp(b.bounds[:, 0]) < 16.0
        v = trimesh.util.concatenate([trimesh.Trimesh(v, f) for v, f, _ in props.vehicle(rng).parts])
        assert 3.5 < np.ptp(v.bounds[:, 0]) < 5.5 and 1.1 < v.bounds[1, 2] < 2.8 and v.bounds[0, 2] == pytest.approx(0.0, abs=1e-9)
        p = props.pavilion(rng)
        pillars = [m for m in (trimesh.Trimesh(v, f) for v, f, _ in p.parts) if 2.2 < np.ptp(m.bounds[:, 2]) < 3.2 and np.ptp(m.bounds[:, 0]) < 0.5]
        assert len(pillars) in (4, 6, 8)


def test_building_windows_are_recesses():
    prop = props.building(np.random.default_rng(3))
    core = trimesh.Trimesh(*prop.parts[0][:2])  # the glass-reflective core behind the facades
    assert prop.parts[0][2] <= props.MATERIALS["glass"][1]
    walls = trimesh.util.concatenate([trimesh.Trimesh(v, f) for v, f, r in prop.parts[1:]])
    # the facades stand proud of the core on all four sides, by the recess depth (0.12-0.3 m)
    depth = (core.bounds[0, :2] - walls.bounds[0, :2])
    assert np.all((depth > 0.11) & (depth < 0.31))


@pytest.fixture(scope="module")
def scenes():
    return {kind: make_scene(np.random.default_rng(4), kind) for kind in SCENE_KINDS}


def test_scenes_are_sized_and_carry_a_reflectivity_per_face(scenes):
    for kind, s in scenes.items():
        half, walk, _ = SCENE_KINDS[kind]
        assert len(s.reflectivity) == len(s.mesh.faces) and s.reflectivity.dtype == np.float32
        assert s.reflectivity.min() >= 0 and s.reflectivity.max() <= 1
        assert s.terrain.half == half and np.allclose(s.terrain.mesh().bounds[:, :2], [[-half, -half], [half, half]], atol=s.terrain.step)
        assert np.all(np.abs(s.mesh.bounds[:, :2]) < half + 8.0)  # props stand on the ground, crowns may overhang its edge
        assert np.isfinite(s.mesh.vertices).all() and (s.mesh.area_faces > 0).all()
        assert s.walk_radius == walk and len(s.obstacles) > 10


def test_scene_kinds_differ_as_their_models(scenes):
    park, forest, yard = scenes["park"], scenes["forest"], scenes["yard"]
    assert len(forest.obstacles) > 3 * len(park.obstacles)  # dense trunks and bushes
    # the forest ground is rougher than the park's and the yard's
    rough = {k: np.std(np.diff(s.terrain.heights, 2, axis=0)) for k, s in scenes.items()}
    assert rough["forest"] > rough["park"] > rough["yard"]
    # the park's pavilion (the only prop whose footprint is a ring of pillars) stands near the centre
    near = np.linalg.norm(park.obstacles[:, :2], axis=1) < 6
    assert near.sum() >= 4
    # the yard's buildings and vehicles make big flat faces: its largest faces (after the ground's) are larger
    assert np.sort(yard.mesh.area_faces)[-200] > np.sort(forest.mesh.area_faces)[-200]


def test_scenes_are_deterministic():
    a, b = (make_scene(np.random.default_rng(9), "park") for _ in range(2))
    assert np.array_equal(a.mesh.vertices, b.mesh.vertices) and np.array_equal(a.reflectivity, b.reflectivity)
