"""`graphite bench --quick` runs in CI: every section, both methods, tables written."""

import json

import pytest
from conftest import DATA, data_path

from graphite_features.cli import main


@pytest.mark.slow
def test_quick_bench_writes_tables(tmp_path):
    data_path("scans", "3dmatch_pair")
    assert main(["bench", "--quick", "-q", "--out", str(tmp_path), "--data", str(DATA)]) == 0
    text = (tmp_path / "benchmarks.md").read_text()
    for heading in ("## objects: Graphite model graphite-scans", "## scans", "## speed"):
        assert heading in text
    results = json.loads((tmp_path / "results.json").read_text())
    assert list(results["objects"]) == ["graphite-scans"]  # the default model, one section per model
    methods = {r["method"] for r in results["objects"]["graphite-scans"]}
    assert methods == {"fpfh", "graphite"}
    scans = results["scans"]["graphite-scans"]
    assert {r["method"] for r in scans} == {"fpfh", "graphite (seeds)", "graphite (keypoints)"}
    speed = results["speed"]["graphite-scans"][0]
    assert speed["seeds"] == 5000 and speed["graphite_per_s"] > 0 and speed["fpfh_per_s"] > 0
    ratios = results["speed_ratios"]["graphite-scans"]
    for part in ("register", "drop_in", "busy"):
        assert ratios[part]["ratio"] > 0
    assert ratios["drop_in"]["points"] > 19_000  # every point of the 2.5 cm fragment
    assert ratios["register"]["radius_scales"] == [1.0, 0.75, 0.5] and set(ratios["register_other_radii"]) == {"1"}
    assert "| `register`, radii x 1 (the default: x 1 0.75 0.5) |" in text  # register's default beside one radius
    graphite_stages = set(ratios["stages"]["graphite"])  # the cascade's first pass settles the bundled pair
    assert graphite_stages >= {"first pass: describe", "first pass: pose", "ICP", "total"}
    assert ratios["stages"]["graphite"]["first_pass_accepted"] == 1.0 and "RANSAC" not in graphite_stages
    assert set(ratios["stages"]["fpfh"]) >= {"describe", "RANSAC", "ICP", "total"}
    assert "Speed ratios against Open3D" in text
    fpfh_scan = next(r for r in scans if r["method"] == "fpfh")
    assert fpfh_scan["registration"]["success_rate"] == 1.0  # the real pair registers with FPFH
    assert (tmp_path / "speed.png").is_file()


def test_speed_ratios_refuses_malformed_register_radii(capsys):
    from graphite_bench import speed

    with pytest.raises(SystemExit):
        speed.main(["--ratios", "--register-radii", "1;0.75"])
    assert "--register-radii takes comma-separated numbers" in capsys.readouterr().err


def test_ratio_table_names_each_other_set_of_radii():
    from graphite_bench.speed import _other_radii_rows

    r = {"register": {"radius_scales": [1.0, 0.75], "fpfh_s": 2.0, "fpfh_best_radius_s": 5.0},
         "register_other_radii": {"1": {"graphite_s": 2.5, "ratio": 0.8, "best_radius_ratio": 2.0},
                                  "1,0.75,0.5": {"graphite_s": 4.0, "ratio": 0.5, "best_radius_ratio": 1.25}}}
    rows = _other_radii_rows(r)
    assert rows[0].startswith("| `register`, radii x 1 (the default: x 1 0.75) | 2.50 s |") and "0.80 / 2.00" in rows[0]
    assert rows[1].startswith("| `register`, radii x 1 0.75 0.5 (the default: x 1 0.75) | 4.00 s |") and "0.50 / 1.25" in rows[1]


def test_interleaved_timings_take_turns_and_give_best_and_median():
    from graphite_bench.speed import _best_interleaved

    calls = []
    fns = [lambda: calls.append("a"), lambda: calls.append("b")]
    (best_a, median_a), (best_b, median_b) = _best_interleaved(fns, repeats=3)
    assert calls == ["a", "b"] * 4  # a warm-up round, then three turns each
    assert 0 <= best_a <= median_a and 0 <= best_b <= median_b
