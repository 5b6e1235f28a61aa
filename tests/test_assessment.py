"""assess_registration tells real registrations from degenerate or failed ones."""

import numpy as np
import pytest
import trimesh
from conftest import data_path

import graphite_features as gf
from graphite_features.errors import InvalidArgumentError


def test_real_pair_at_ground_truth_succeeds_and_identity_fails():
    folder = data_path("scans", "3dmatch_pair")
    src, ref, gt = (np.load(folder / f) for f in ("src.npy", "ref.npy", "gt.npy"))
    good = gf.assess_registration(src, ref, gt, 0.025)
    assert good.success and good.reason == "" and good.fitness > 0.3
    bad = gf.assess_registration(src, ref, np.eye(4), 0.025)
    assert not bad.success and "fitness" in bad.reason


@pytest.mark.parametrize("shape", ["plane", "sphere", "cylinder"])
def test_symmetric_shapes_are_flagged_even_at_high_fitness(shape):
    rng = np.random.default_rng(0)
    if shape == "plane":
        a = np.c_[rng.uniform(0, 1, (3000, 2)), np.zeros(3000)]
        b = np.c_[rng.uniform(0, 1, (3000, 2)), np.zeros(3000)]
    else:
        mesh = trimesh.creation.icosphere(4) if shape == "sphere" else trimesh.creation.cylinder(0.5, 2, sections=64)
        a = trimesh.sample.sample_surface(mesh, 3000, seed=1)[0]
        b = trimesh.sample.sample_surface(mesh, 3000, seed=2)[0]
    result = gf.register(a, b, 0.04, features="fpfh")  # never raises
    verdict = gf.assess_registration(a, b, result, 0.04)
    assert verdict.fitness > 0.5, "the degenerate case looks good by fitness alone"
    assert not verdict.success and "conditioning" in verdict.reason


def test_box_is_well_conditioned():
    mesh = trimesh.creation.box((1, 0.7, 0.4))
    a = trimesh.sample.sample_surface(mesh, 3000, seed=1)[0]
    verdict = gf.assess_registration(a, a, np.eye(4), 0.04)
    assert verdict.success and verdict.conditioning > 0.05


def test_no_overlap():
    a = np.random.default_rng(0).random((500, 3))
    verdict = gf.assess_registration(a, a + 10.0, np.eye(4), 0.05)
    assert not verdict.success and verdict.fitness == 0.0 and "overlap" in verdict.reason


def test_bad_distance():
    a = np.random.default_rng(0).random((50, 3))
    with pytest.raises(InvalidArgumentError, match="max_distance"):
        gf.assess_registration(a, a, np.eye(4), 0.0)
