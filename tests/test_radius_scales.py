"""Several patch radii side by side: the blocks are the single-radius descriptors, and bad scales are refused."""

import numpy as np
import pytest

import graphite_features as gf
from graphite_features.config import RegistrationConfig
from graphite_features.errors import InvalidArgumentError
from graphite_features.registration import default_extractor


@pytest.fixture(scope="module")
def cloud():
    rng = np.random.default_rng(0)
    xy = rng.random((3000, 2))
    return np.column_stack([xy, 0.2 * np.sin(6 * xy[:, 0]) * np.cos(4 * xy[:, 1])])


def test_side_by_side_blocks_are_the_single_radius_descriptors(cloud):
    one = gf.GraphiteExtractor(patch_radius=0.2, num_seeds=40, viewpoint=(0, 0, 5))
    both = one.replace(radius_scales=(1.0, 0.75))
    a, b = one.compute(cloud), both.compute(cloud)
    small = one.replace(patch_radius=0.15).compute(cloud)
    assert b.descriptors.shape == (40, 64) and b.descriptors.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(b.descriptors, axis=1), 1.0, atol=1e-6)
    np.testing.assert_allclose(b.descriptors[:, :32] * np.sqrt(2), a.descriptors, atol=1e-6)
    np.testing.assert_allclose(b.descriptors[:, 32:] * np.sqrt(2), small.descriptors, atol=1e-6)
    np.testing.assert_array_equal(b.scores, a.scores)  # keypoints and scores: the first radius
    np.testing.assert_array_equal(b.keypoint_indices, a.keypoint_indices)
    calls = []
    both.compute_descriptors(cloud, progress=lambda done, total: calls.append((done, total)))
    assert calls[-1] == (80, 80)  # every radius's patches count


def test_radii_sharing_one_search_describe_as_each_radius_alone(cloud):
    """The smaller radius's patches are cut from the larger one's search; the descriptors are
    those of each radius described alone, bit for bit (one thread: the same float rounding)."""
    one = gf.GraphiteExtractor(patch_radius=0.2, num_seeds=40, viewpoint=(0, 0, 5), num_threads=1)
    three = one.replace(radius_scales=(0.75, 1.0, 0.5)).compute_descriptors(cloud)
    for i, r in enumerate((0.15, 0.2, 0.1)):
        alone = one.replace(patch_radius=r).compute_descriptors(cloud)
        np.testing.assert_array_equal(three[:, 32 * i:32 * (i + 1)], alone / np.float32(np.sqrt(3)))


@pytest.mark.parametrize("bad", [(), (0.0,), (1.0, -0.5), (1.0, float("nan")), ("wide",), 1.0])
def test_bad_radius_scales_are_refused(bad):
    with pytest.raises(InvalidArgumentError, match="radius_scales"):
        gf.GraphiteExtractor(radius_scales=bad)


def test_radius_scales_need_a_radius():
    with pytest.raises(InvalidArgumentError, match="nearest-neighbour"):
        gf.GraphiteExtractor(patch_radius="knn", radius_scales=(1.0, 0.5))
    assert gf.GraphiteExtractor(patch_radius="knn").options.radius_scales == (1.0,)


def test_registration_config_carries_the_scales_to_the_default_extractor():
    ext = default_extractor(0.025, config=RegistrationConfig(graphite_radius_scales=(1.0, 0.75)))
    assert ext.options.radius_scales == (1.0, 0.75)
    assert default_extractor(0.025).options.radius_scales == (1.0, 0.75, 0.5)  # graphite-scans's own register radii
    assert default_extractor(0.025, "graphite-objects").options.radius_scales == (1.0,)
    one = RegistrationConfig(graphite_radius_scales=(1.0,))
    assert default_extractor(0.025, config=one).options.radius_scales == (1.0,)
    for bad in ((), (1.0, 0.0), [1.0, 0.75], (True,)):
        with pytest.raises(InvalidArgumentError, match="graphite_radius_scales"):
            RegistrationConfig(graphite_radius_scales=bad)
