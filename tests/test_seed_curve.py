"""The patches-per-cloud curve: evenly spread pairs, one row per setting and list, recall as the scene mean."""

import numpy as np
import pytest
from conftest import data_path

from graphite_bench.seed_curve import curve_settings, run_curve, spread_pairs


def test_spread_pairs_takes_both_ends_and_never_repeats():
    assert spread_pairs(list(range(10)), 3) == [0, 4, 9]  # rounded linspace: first, middle, last
    assert spread_pairs(list(range(4)), 10) == [0, 1, 2, 3]
    picked = spread_pairs(list(range(506)), 12)
    assert len(set(picked)) == 12 and picked[0] == 0 and picked[-1] == 505


def test_settings_run_fpfh_first_and_filtered_only_drops_graphite_s_unfiltered_rows():
    import graphite_features as gf

    ext = gf.GraphiteExtractor(num_seeds=10)
    names = [name for name, _ in curve_settings(ext, [1000, 1250], [], consistency_factors=(4.0,))]
    assert names == ["fpfh (5 voxels)", "fpfh (5 voxels), filtered 4 v", "graphite 1000 patches",
                     "graphite 1000 patches, filtered 4 v", "graphite 1250 patches", "graphite 1250 patches, filtered 4 v"]
    rows = curve_settings(ext, [1250], [], consistency_factors=(4.0, 8.0), filtered_only=True)
    assert [name for name, _ in rows] == ["fpfh (5 voxels)", "fpfh (5 voxels), filtered 4 v", "fpfh (5 voxels), filtered 8 v",
                                          "graphite 1250 patches, filtered 4 v", "graphite 1250 patches, filtered 8 v"]
    config = rows[-1][1]["config"]
    assert config.consistency_filter and config.consistency_distance_factor == 8.0
    on = gf.RegistrationConfig(consistency_filter=True, max_iteration=7)
    plain = dict(curve_settings(ext, [1000], [], config=on))["graphite 1000 patches"]["config"]
    assert not plain.consistency_filter and plain.max_iteration == 7  # unnamed rows run unfiltered, other settings kept
    assert rows[-1][1]["features"].options.num_seeds == 1250 and rows[-1][1]["mutual_filter"] is True
    assert all(options["mutual_filter"] is False for _, options in curve_settings(ext, [1000], [], mutual=False))


@pytest.mark.slow
def test_run_curve_registers_real_pairs_and_means_over_scenes():
    data = data_path()
    rows = run_curve(data, ["3dmatch_redkitchen", "3dmatch_home_at"], ["3DMatch"], 1, [300], [], 1, log=lambda *_: None,
                     fpfh=False, consistency_factors=(4.0,), mutual=False)
    row, filtered = rows
    assert filtered["setting"] == "graphite 300 patches, filtered 4 v, one-way" and filtered["pairs"] == 2
    assert row["setting"] == "graphite 300 patches, one-way" and row["list"] == "3DMatch" and row["pairs"] == 2
    assert set(row["per_scene"]) == {"3dmatch_redkitchen", "3dmatch_home_at"}
    assert row["recall"] == np.mean(list(row["per_scene"].values()))
    assert all(isinstance(ok, bool) for oks in row["successes"].values() for ok in oks)


def test_ransac_options_change_only_the_stopping_criteria_and_refuse_bad_values(capsys):
    import argparse

    import graphite_features as gf
    from graphite_bench.seed_curve import main, ransac_config

    ap = argparse.ArgumentParser()
    cfg = ransac_config(ap, 1_000_000, 0.9999)
    assert (cfg.max_iteration, cfg.confidence) == (1_000_000, 0.9999)
    assert ransac_config(ap, None, None) == gf.RegistrationConfig()
    assert ransac_config(ap, None, None, None, "ransac").estimator == "ransac"
    for bad in (["--ransac-confidence", "1.5"], ["--ransac-iterations", "0"]):
        with pytest.raises(SystemExit) as exit_info:
            main(bad)
        assert exit_info.value.code == 2
    assert "max_iteration must be an integer >= 1" in capsys.readouterr().err


def test_consistency_filter_factors_default_to_the_config_s_and_refuse_bad_ones(capsys):
    import argparse

    from graphite_bench.seed_curve import consistency_factors, main

    ap = argparse.ArgumentParser()
    assert consistency_factors(ap, None) == () and consistency_factors(ap, []) == (4.0,)
    assert consistency_factors(ap, [4, 8]) == (4, 8)
    with pytest.raises(SystemExit) as exit_info:
        main(["--consistency-filter", "-1"])
    assert exit_info.value.code == 2
    assert "consistency_distance_factor" in capsys.readouterr().err
