"""Two radii side by side: unit length, and nearest neighbours follow the summed squared distances."""

import numpy as np

from graphite_bench.two_radii import markdown, side_by_side


def _unit(rng, n, d):
    x = rng.normal(size=(n, d))
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def test_side_by_side_is_unit_and_its_distance_mixes_both():
    rng = np.random.default_rng(0)
    a1, a2, b1, b2 = (_unit(rng, 50, 32) for _ in range(4))
    a, b = side_by_side(a1, a2), side_by_side(b1, b2)
    np.testing.assert_allclose(np.linalg.norm(a, axis=1), 1.0)
    d2 = ((a[:, None] - b[None]) ** 2).sum(axis=2)
    parts = (((a1[:, None] - b1[None]) ** 2).sum(axis=2) + ((a2[:, None] - b2[None]) ** 2).sum(axis=2)) / 2
    np.testing.assert_allclose(d2, parts, atol=1e-12)


def test_markdown_has_a_row_per_list():
    cell = {"fmr": 0.5, "inlier_ratio": 0.1}
    result = {f"{n}/{w}": {"list": n, "way": w, **cell} for n in ("3DMatch", "3DLoMatch") for w in ("R1", "R2", "both")}
    table = markdown(result, (16.0, 12.0)).splitlines()
    assert table[0] == "| list | 16 voxels | 12 voxels | both, side by side |"
    assert table[2].startswith("| 3DMatch | 50.0 / 10.0") and table[3].startswith("| 3DLoMatch")


def test_three_radii_side_by_side_is_unit_and_its_table_names_them():
    rng = np.random.default_rng(1)
    d = side_by_side(*(_unit(rng, 20, 32) for _ in range(3)))
    assert d.shape == (20, 96)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)
    cell = {"fmr": 0.25, "inlier_ratio": 0.05}
    result = {f"{n}/{w}": {"list": n, "way": w, **cell} for n in ("3DMatch", "3DLoMatch") for w in ("R1", "R2", "R3", "both")}
    assert markdown(result, (20.0, 16.0, 12.0)).splitlines()[0] == "| list | 20 voxels | 16 voxels | 12 voxels | all 3, side by side |"


def test_one_radius_is_refused(capsys):
    import pytest

    from graphite_bench.two_radii import main

    with pytest.raises(SystemExit):
        main(["--radii-voxels", "16"])
    assert "two or more distinct" in capsys.readouterr().err
