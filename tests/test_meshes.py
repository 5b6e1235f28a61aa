"""Tests for graphite_train.meshes: loading the shared meshes and their committed train / held-out
split (uses ../shared/data)."""

import hashlib
import json
import warnings
from pathlib import Path

import numpy as np
import pytest
import trimesh

from graphite_train.meshes import (
    MeshSplitError,
    UnlistedMeshWarning,
    list_mesh_files,
    load_meshes,
    load_unit_mesh,
    read_manifest,
    read_mesh_split,
)

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
MESH_DIR = DATA / "meshes"
MANIFEST = Path(__file__).resolve().parents[1] / "training" / "graphite_train" / "mesh_split.json"



def former_split(names: list[str], held_out_fraction: float = 0.25, seed: int = 0) -> tuple[list[str], list[str]]:
    """The hash-ranked rule the manifest replaced (graphite_bench.protocols.split_meshes, kept here to check
    that the manifest is that split): names ranked by sha256(f"{seed}:{name}"), the first
    round(fraction * n) held out, at least one on each side."""
    n = len(names)
    n_test = min(max(int(round(held_out_fraction * n)), 1), n - 1)
    ranked = sorted(names, key=lambda name: (hashlib.sha256(f"{seed}:{name}".encode()).hexdigest(), name))
    return sorted(ranked[n_test:]), sorted(ranked[:n_test])


# --------------------------------------------------------------------------- meshes
def test_every_shared_mesh_loads(mesh_files):
    meshes, failures = load_meshes(MESH_DIR)
    assert failures == {}, f"meshes failed to load: {failures}"
    assert sorted(meshes) == sorted(p.stem for p in mesh_files)
    for name, mesh in meshes.items():
        v = np.asarray(mesh.vertices)
        assert np.max(np.linalg.norm(v, axis=1)) == pytest.approx(1.0), name
        np.testing.assert_allclose(0.5 * (v.min(0) + v.max(0)), 0.0, atol=1e-9, err_msg=name)
        assert mesh.area > 0, name


def test_load_unit_mesh_errors_and_multibody(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_unit_mesh(tmp_path / "nope.ply")
    empty = tmp_path / "empty.ply"
    empty.write_bytes(b"")
    with pytest.raises(ValueError):
        load_unit_mesh(empty)
    cloud = tmp_path / "cloud.ply"
    trimesh.PointCloud(np.random.default_rng(0).normal(size=(50, 3))).export(cloud)
    with pytest.raises(ValueError):
        load_unit_mesh(cloud)
    flat = tmp_path / "flat.ply"  # every face has zero area
    trimesh.Trimesh(vertices=[[0, 0, 0], [1, 0, 0], [2, 0, 0]], faces=[[0, 1, 2]], process=False).export(flat)
    with pytest.raises(ValueError):
        load_unit_mesh(flat)
    # a scene with two bodies is concatenated
    a = trimesh.creation.box(extents=[1, 1, 1])
    b = trimesh.creation.box(extents=[1, 1, 1])
    b.apply_translation([3, 0, 0])
    scene_path = tmp_path / "two.glb"
    trimesh.Scene([a, b]).export(scene_path)
    mesh = load_unit_mesh(scene_path)
    assert len(mesh.faces) == 24
    assert np.max(np.linalg.norm(mesh.vertices, axis=1)) == pytest.approx(1.0)
    meshes, failures = load_meshes([scene_path, empty, cloud])
    assert list(meshes) == ["two"] and set(failures) == {"empty", "cloud"}


# --------------------------------------------------------------------------- the split manifest
def test_manifest_reproduces_the_former_split(mesh_files):
    train, held_out = former_split([p.name for p in mesh_files])
    split = read_mesh_split(MESH_DIR)
    assert [p.name for p in split.train] == train and [p.name for p in split.held_out] == held_out
    assert len(split.train) == 21 and len(split.held_out) == 7
    assert all(p.parent == MESH_DIR for p in split.train + split.held_out)
    manifest = read_manifest()
    assert manifest["train"] == train and manifest["held_out"] == held_out and manifest["held_out_fraction"] == 0.25
    assert json.loads(MANIFEST.read_text()) == manifest  # the package data is the committed file
    # the held-out objects of the model card's tables
    assert [p.stem for p in split.held_out] == ["boolean", "capsule", "cylinder", "duck", "large_block_obb", "pins", "tube"]


def _copy(mesh_files, folder: Path) -> Path:
    folder.mkdir()
    for p in mesh_files:
        (folder / p.name).write_bytes(b"")  # the split reads names, not contents
    return folder


def test_adding_meshes_moves_no_held_out_mesh(tmp_path, mesh_files):
    before = read_mesh_split(MESH_DIR)
    folder = _copy(mesh_files, tmp_path / "meshes")
    # names that the former rule would have ranked into the held-out share, and others
    added = ["aaa.ply", "zz_new_part.stl", "extra.obj"] + [f"mesh{k}.ply" for k in range(10)]
    for name in added:
        (folder / name).write_bytes(b"")
    (folder / "notes.txt").write_text("not a mesh")
    names = [p.name for p in list_mesh_files(folder)]
    assert former_split(names)[1] != [p.name for p in before.held_out]  # the old rule would have moved some
    with pytest.warns(UnlistedMeshWarning, match="neither trained on nor evaluated") as caught:
        after = read_mesh_split(folder)
    message = str(caught[0].message)
    assert all(name in message for name in added) and "notes.txt" not in message
    assert [p.name for p in after.held_out] == [p.name for p in before.held_out]
    assert [p.name for p in after.train] == [p.name for p in before.train]
    assert not set(added) & {p.name for p in after.train + after.held_out}


def test_the_shared_folder_reads_without_a_warning(mesh_files):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        read_mesh_split(MESH_DIR)


def test_a_listed_mesh_missing_from_the_folder_is_an_error(tmp_path, mesh_files):
    folder = _copy(mesh_files, tmp_path / "meshes")
    (folder / "duck.ply").unlink()
    (folder / "box.ply").unlink()
    with pytest.raises(MeshSplitError, match="2 mesh.*not in .*box.ply, duck.ply"):
        read_mesh_split(folder)
    with pytest.raises(ValueError):  # MeshSplitError is an InvalidArgumentError, so a ValueError
        read_mesh_split(folder)
    with pytest.raises(FileNotFoundError):
        read_mesh_split(tmp_path / "nowhere")


def test_the_held_out_fraction_is_the_manifests(mesh_files):
    assert read_mesh_split(MESH_DIR, held_out_fraction=0.25) == read_mesh_split(MESH_DIR)
    with pytest.raises(MeshSplitError, match="held_out_fraction 0.3 differs"):
        read_mesh_split(MESH_DIR, held_out_fraction=0.3)


def test_another_manifest(tmp_path, mesh_files):
    manifest = tmp_path / "split.json"
    manifest.write_text(json.dumps({"train": ["box.ply", "balla.ply"], "held_out": ["duck.ply"]}))
    with pytest.warns(UnlistedMeshWarning, match="25 mesh file"):
        split = read_mesh_split(MESH_DIR, manifest)
    assert [p.name for p in split.train] == ["balla.ply", "box.ply"] and [p.name for p in split.held_out] == ["duck.ply"]


@pytest.mark.parametrize("content, match", [
    ("not json", "not JSON"),
    (json.dumps({"train": ["a.ply"]}), "'held_out' must be"),
    (json.dumps({"train": [], "held_out": ["a.ply"]}), "'train' must be"),
    (json.dumps({"train": ["../a.ply"], "held_out": ["b.ply"]}), "file names"),
    (json.dumps({"train": ["a.ply", "a.ply"], "held_out": ["b.ply"]}), "twice"),
    (json.dumps({"train": ["a.ply", "b.ply"], "held_out": ["b.ply"]}), "both training and held-out: b.ply"),
])
def test_a_malformed_manifest_is_an_error(tmp_path, content, match):
    manifest = tmp_path / "split.json"
    manifest.write_text(content)
    with pytest.raises(MeshSplitError, match=match):
        read_manifest(manifest)
