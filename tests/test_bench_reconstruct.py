"""The reconstruction benchmark's scoring: gt.log's convention (T maps scan j into scan i), components, the lists."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import data_path, homogeneous, rz

from graphite_bench.reconstruction import component_figures, pair_lists, scene_files, score


def _poses():
    return [homogeneous(rz(10.0 * k), [k, 0.5 * k, 0.0]) for k in range(4)]


def test_a_pair_is_scored_as_gt_log_maps_scan_j_into_scan_i():
    poses = _poses()
    listed = [(i, j, np.linalg.inv(poses[i]) @ poses[j]) for i, j in ((0, 1), (0, 3), (1, 2))]
    assert score(poses, [0] * 4, listed) == {"pairs": 3, "right": 1.0, "strict": 1.0}
    backwards = [(i, j, np.linalg.inv(poses[j]) @ poses[i]) for i, j, _ in listed]  # i into j: the other convention
    assert score(poses, [0] * 4, backwards)["right"] == 0.0


def test_pairs_across_components_or_left_out_are_wrong():
    poses = _poses()
    listed = [(i, j, np.linalg.inv(poses[i]) @ poses[j]) for i, j in ((0, 1), (2, 3), (1, 2))]
    assert score(poses, [0, 0, 1, 1], listed)["right"] == 2 / 3
    assert score(poses[:3] + [None], [0, 0, 0, None], listed)["right"] == 2 / 3
    assert component_figures([0, 0, 1, None]) == {"largest_share": 0.5, "components": 2}


def test_the_scenes_and_their_official_lists_are_read():
    files = scene_files(data_path(), "3dmatch_redkitchen")
    assert len(files) == 60 and files[10].name == "cloud_bin_10.npy"
    lists = pair_lists(data_path(), "3dmatch_redkitchen", 60)
    assert (len(lists["3DMatch"]), len(lists["3DLoMatch"])) == (506, 525)
    assert len(pair_lists(data_path(), "eth_gazebo_summer", 32)["ETH"]) == 184
    assert all(j > i for i, j, _ in lists["3DMatch"])


def test_the_open3d_recipe_without_graphite_s_pairs_is_refused(tmp_path):
    from graphite_bench.reconstruction import evaluate
    from graphite_features.errors import InvalidArgumentError

    with pytest.raises(InvalidArgumentError, match="include graphite"):
        evaluate(data_path(), tmp_path, scenes=["3dmatch_redkitchen"], methods=["fpfh", "open3d"])
