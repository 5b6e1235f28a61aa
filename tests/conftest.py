"""Shared fixtures. Real data is read from ../shared/data; a missing folder fails loudly."""

from __future__ import annotations

import threading
import warnings
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
import torch
import trimesh

import graphite_features as gf
from graphite_features.network import GraphiteNet
from graphite_train.meshes import load_unit_mesh

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"

warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta state")

# One torch and one Open3D thread unless a test asks for more (tests/test_threads.py sets and
# restores its own counts): with other processes busy on a small machine, the default one thread
# per core stalls every parallel op at its barrier (the trainer tests took 5-10 s each instead of
# 0.2 s at load 3 on 2 cores), and the SDK's default count would follow the load from test to test.
torch.set_num_threads(1)
o3d.utility.set_max_threads(1)


def data_path(*parts: str) -> Path:
    path = DATA.joinpath(*parts)
    if not path.exists():
        pytest.fail(f"shared test data missing: {path}")
    return path


def rz(deg: float) -> np.ndarray:
    """(3, 3) rotation by ``deg`` degrees about z."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_euler("z", deg, degrees=True).as_matrix()


def zyx(z: float, y: float, x: float) -> np.ndarray:
    """(3, 3) rotation from intrinsic z-y-x Euler angles in degrees (DCP's convention)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_euler("zyx", [z, y, x], degrees=True).as_matrix()


def homogeneous(R=None, t=None) -> np.ndarray:
    """(4, 4) transform from a rotation (3, 3) and a translation (3,), identity where omitted."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if t is not None:
        T[:3, 3] = t
    return T


@pytest.fixture(scope="module")
def mesh_files():
    """The 28 shared mesh files, sorted by name."""
    from graphite_train.meshes import list_mesh_files

    mesh_dir = DATA / "meshes"
    if not mesh_dir.is_dir():
        pytest.fail(f"shared mesh data missing: expected {mesh_dir}")
    files = list_mesh_files(mesh_dir)
    assert len(files) == 28, f"expected 28 meshes in {mesh_dir}, found {len(files)}"
    return files


@pytest.fixture(scope="session")
def random_net() -> GraphiteNet:
    """A GraphiteNet from seeded random initialisation (tests must not depend on trained weights)."""
    torch.manual_seed(1234)
    return GraphiteNet().eval()


@pytest.fixture(scope="session")
def object_extractor(random_net) -> gf.GraphiteExtractor:
    """Extractor scaled for unit-size objects."""
    return gf.GraphiteExtractor(weights=random_net, patch_radius=0.3, patch_size=128, num_seeds=150)


@pytest.fixture(scope="session")
def duck_cloud() -> np.ndarray:
    """(3000, 6) points + face normals sampled on a unit-size real mesh."""
    mesh = load_unit_mesh(data_path("meshes", "duck.ply"))
    pts, face = trimesh.sample.sample_surface(mesh, 3000, seed=1)
    return np.hstack([pts, mesh.face_normals[face]])


def rigid(seed: int = 3, translation=(0.3, -1.0, 2.0)) -> np.ndarray:
    """A 4x4 rigid motion with a random rotation."""
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    T[:3, 3] = translation
    return T


class _SeenThreads(list):
    """torch's thread count at each network run; ``names``: the Python thread each ran on."""

    def __init__(self):
        super().__init__()
        self.names = []

    def clear(self):
        super().clear()
        self.names.clear()


@pytest.fixture()
def seen_threads(monkeypatch):
    """Records torch's thread count (and the Python thread) each time the network runs."""
    seen = _SeenThreads()
    forward = GraphiteNet.forward_patches

    def spy(self, *args, **kwargs):
        seen.append(torch.get_num_threads())
        seen.names.append(threading.current_thread().name)
        return forward(self, *args, **kwargs)

    monkeypatch.setattr(GraphiteNet, "forward_patches", spy)
    return seen
