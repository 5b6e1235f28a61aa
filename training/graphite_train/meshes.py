"""The shared meshes: listing, loading (unit-normalised) and the committed train / held-out split.

Training uses the training meshes and the benchmark harness (``benchmarks/``) evaluates on the
held-out ones; both read them from here, so training never imports the harness. The split is a
committed manifest, ``mesh_split.json`` beside this module (package data): it names every
training and held-out mesh file, so adding a mesh to the folder never moves a held-out mesh into
training. It was written once from the former hash-ranked split (``sha256(f"0:{file_name}")``,
held-out fraction 0.25) of the 28 meshes of ``shared/data/meshes`` and reproduces it exactly.

:func:`read_mesh_split` checks the folder against the manifest: a listed name missing from the
folder is an error (:class:`MeshSplitError`); a mesh file in the folder that the manifest does not
list is neither trained on nor evaluated and is reported with a :class:`UnlistedMeshWarning`
(add it to one side of the manifest to use it).
"""

from __future__ import annotations

import importlib.resources
import json
import warnings
from collections.abc import Iterable
from pathlib import Path
from typing import NamedTuple

import numpy as np
import trimesh

from graphite_features.errors import InvalidArgumentError

__all__ = [
    "MANIFEST_NAME",
    "MESH_EXTENSIONS",
    "MeshSplit",
    "MeshSplitError",
    "UnlistedMeshWarning",
    "list_mesh_files",
    "load_meshes",
    "load_unit_mesh",
    "read_manifest",
    "read_mesh_split",
]

PathLike = str | Path

#: The committed split's file name, package data of graphite_train.
MANIFEST_NAME = "mesh_split.json"

#: File extensions treated as meshes by :func:`list_mesh_files`.
MESH_EXTENSIONS = (".ply", ".obj", ".stl", ".off", ".glb", ".gltf", ".dae", ".3mf")


# --------------------------------------------------------------------------- meshes
def list_mesh_files(mesh_dir: PathLike) -> list[Path]:
    """List mesh files in a folder (non-recursive), sorted by file name.

    Args:
        mesh_dir: Folder holding mesh files with an extension in
            :data:`MESH_EXTENSIONS` (case-insensitive).

    Returns:
        Paths sorted by file name.

    Raises:
        FileNotFoundError: If ``mesh_dir`` is not an existing folder.
    """
    d = Path(mesh_dir)
    if not d.is_dir():
        raise FileNotFoundError(f"mesh folder not found: {d}")
    files = [p for p in d.iterdir() if p.is_file() and p.suffix.lower() in MESH_EXTENSIONS]
    return sorted(files, key=lambda p: p.name)


def _to_single_mesh(loaded, path: Path) -> trimesh.Trimesh:
    """Concatenate whatever trimesh returned into one Trimesh."""
    if isinstance(loaded, trimesh.Trimesh):
        return loaded
    if isinstance(loaded, trimesh.Scene):
        geoms = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)]
    elif isinstance(loaded, (list, tuple)):
        geoms = [g for g in loaded if isinstance(g, trimesh.Trimesh)]
    else:
        geoms = []
    if not geoms:
        raise ValueError(f"{path.name}: file holds no triangle mesh (got {type(loaded).__name__})")
    return geoms[0] if len(geoms) == 1 else trimesh.util.concatenate(geoms)


def load_unit_mesh(path: PathLike) -> trimesh.Trimesh:
    """Load a mesh and normalise it to the unit sphere.

    Multi-body files and scenes are concatenated into one mesh. Faces with zero
    area, faces touching non-finite vertices and unreferenced vertices are
    dropped. The mesh is then translated so its axis-aligned bounding-box centre
    is at the origin and scaled uniformly so that the **farthest vertex lies at
    distance 1** from the origin (the object fits the unit sphere, as ModelNet40
    objects do in DCP). Units of the file are irrelevant after this.

    Args:
        path: Mesh file readable by trimesh (PLY, OBJ, STL, GLB, ...).

    Returns:
        A new :class:`trimesh.Trimesh`, float64 vertices, max vertex norm 1.

    Raises:
        FileNotFoundError: If ``path`` does not exist.
        ValueError: If the file cannot be parsed, has no faces, zero surface
            area or zero extent.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"mesh file not found: {p}")
    try:
        loaded = trimesh.load(str(p), force="mesh")
    except Exception as exc:  # trimesh raises many exception types on bad files
        raise ValueError(f"{p.name}: could not be loaded by trimesh: {exc!r}") from exc
    mesh = _to_single_mesh(loaded, p)

    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    if faces.ndim != 2 or faces.shape[0] == 0 or vertices.shape[0] == 0:
        raise ValueError(f"{p.name}: mesh is empty (no faces)")
    finite_v = np.all(np.isfinite(vertices), axis=1)
    faces = faces[np.all(finite_v[faces], axis=1)]
    if faces.shape[0]:
        tri = vertices[faces]
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        faces = faces[area > 0]
    if faces.shape[0] == 0:
        raise ValueError(f"{p.name}: mesh has no non-degenerate faces (zero surface area)")
    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=False)
    mesh.remove_unreferenced_vertices()

    v = np.asarray(mesh.vertices, dtype=np.float64)
    centre = 0.5 * (v.min(axis=0) + v.max(axis=0))
    v = v - centre
    radius = float(np.max(np.linalg.norm(v, axis=1)))
    if not np.isfinite(radius) or radius <= 0:
        raise ValueError(f"{p.name}: mesh has zero extent")
    return trimesh.Trimesh(vertices=v / radius, faces=np.asarray(mesh.faces), process=False)


def load_meshes(
    paths: PathLike | Iterable[PathLike],
) -> tuple[dict[str, trimesh.Trimesh], dict[str, str]]:
    """Load several meshes with :func:`load_unit_mesh`, reporting failures.

    Args:
        paths: A folder (all files from :func:`list_mesh_files`) or an iterable
            of mesh paths.

    Returns:
        ``(meshes, failures)``: ``meshes`` maps file stem to the normalised mesh
        (in input order); ``failures`` maps file stem to the error message of
        every file that could not be loaded.
    """
    if isinstance(paths, (str, Path)) and Path(paths).is_dir():
        paths = list_mesh_files(paths)
    elif isinstance(paths, (str, Path)):
        paths = [paths]
    meshes: dict[str, trimesh.Trimesh] = {}
    failures: dict[str, str] = {}
    for path in paths:
        p = Path(path)
        try:
            meshes[p.stem] = load_unit_mesh(p)
        except (ValueError, FileNotFoundError) as exc:
            failures[p.stem] = str(exc)
    return meshes, failures


# --------------------------------------------------------------------------- the split
class MeshSplitError(InvalidArgumentError):
    """The mesh folder or the manifest does not match: a listed mesh is missing, or the manifest is malformed."""


class UnlistedMeshWarning(UserWarning):
    """A mesh file of the folder is in neither list of the manifest: it is neither trained on nor evaluated."""


class MeshSplit(NamedTuple):
    """Paths of the training and held-out meshes of a folder, each sorted by file name."""

    train: list[Path]
    held_out: list[Path]


def read_manifest(manifest: PathLike | None = None) -> dict:
    """The split manifest as a dict with ``train`` and ``held_out`` (lists of file names) and its
    provenance (``held_out_fraction``, ``origin``); ``manifest`` None reads the committed one.

    Raises:
        MeshSplitError: the file is not a valid manifest (lists missing, not names, a duplicate,
            a name on both sides, or no mesh on one side).
    """
    if manifest is None:
        text = importlib.resources.files("graphite_train").joinpath(MANIFEST_NAME).read_text(encoding="utf-8")
        where = f"graphite_train/{MANIFEST_NAME}"
    else:
        text, where = Path(manifest).read_text(encoding="utf-8"), str(manifest)
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise MeshSplitError(f"{where}: not JSON ({exc})") from None
    for side in ("train", "held_out"):
        names = data.get(side) if isinstance(data, dict) else None
        if not isinstance(names, list) or not names or not all(isinstance(n, str) and n and Path(n).name == n for n in names):
            raise MeshSplitError(f"{where}: {side!r} must be a non-empty list of mesh file names")
        if len(set(names)) != len(names):
            raise MeshSplitError(f"{where}: {side!r} lists a name twice")
    both = sorted(set(data["train"]) & set(data["held_out"]))
    if both:
        raise MeshSplitError(f"{where}: listed as both training and held-out: {', '.join(both)}")
    return data


def read_mesh_split(mesh_dir: PathLike, manifest: PathLike | None = None, *,
                    held_out_fraction: float | None = None) -> MeshSplit:
    """The training and held-out meshes of ``mesh_dir`` as the manifest lists them.

    Args:
        mesh_dir: the mesh folder (``shared/data/meshes``).
        manifest: a manifest file; None: the committed ``graphite_train/mesh_split.json``.
        held_out_fraction: when given (the training configurations carry it), it must be the
            manifest's ``held_out_fraction``: the share is fixed by the manifest, not chosen here.

    Returns:
        ``MeshSplit(train, held_out)``: paths in ``mesh_dir``, each list sorted by file name.

    Raises:
        FileNotFoundError: ``mesh_dir`` is not a folder.
        MeshSplitError: a name of the manifest has no file in ``mesh_dir``, the manifest is
            malformed, or ``held_out_fraction`` differs from the manifest's.

    Warns:
        UnlistedMeshWarning: mesh files of the folder that the manifest does not list (they are
            left out of both lists).
    """
    data = read_manifest(manifest)
    if held_out_fraction is not None and held_out_fraction != data.get("held_out_fraction"):
        raise MeshSplitError(f"held_out_fraction {held_out_fraction} differs from the mesh split manifest's "
                             f"{data.get('held_out_fraction')}: the split is the committed manifest "
                             f"(graphite_train/{MANIFEST_NAME}); write another manifest to change it")
    files = {p.name: p for p in list_mesh_files(mesh_dir)}
    listed = set(data["train"]) | set(data["held_out"])
    missing = sorted(listed - set(files))
    if missing:
        raise MeshSplitError(f"{len(missing)} mesh(es) of the split manifest are not in {mesh_dir}: {', '.join(missing)}")
    unlisted = sorted(set(files) - listed)
    if unlisted:
        warnings.warn(f"{len(unlisted)} mesh file(s) in {mesh_dir} are not in the mesh split manifest, so neither "
                      f"trained on nor evaluated: {', '.join(unlisted)} (add them to graphite_train/{MANIFEST_NAME})",
                      UnlistedMeshWarning, stacklevel=2)
    return MeshSplit(train=[files[n] for n in sorted(data["train"])], held_out=[files[n] for n in sorted(data["held_out"])])
