"""Bad and awkward input: every case gets a clear error or a correct answer (docs/robustness.md)."""

import json
import subprocess
import sys
import threading
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import graphite_features as gf
from graphite_features.errors import InvalidArgumentError, InvalidPointCloudError, WeightsError

SEEDS = np.arange(0, 3000, 100)


@pytest.fixture(scope="module")
def cloud(duck_cloud):
    return duck_cloud


@pytest.mark.parametrize("n", [0, 1, 2, 3, 15])
def test_too_few_points(object_extractor, n):
    with pytest.raises(InvalidPointCloudError, match="at least 16 points"):
        object_extractor.compute(np.random.default_rng(0).random((n, 3)))


def test_fewer_points_than_a_patch_works(random_net):
    pts = np.random.default_rng(0).random((20, 3))
    with pytest.warns(gf.GraphiteWarning, match="patch_radius=10 exceeds the cloud's bounding-box diagonal"), \
            pytest.warns(gf.GraphiteWarning, match="too dense for patch_radius=10"):
        out = gf.GraphiteExtractor(weights=random_net, patch_radius=10.0, patch_size=225).compute(pts)
    assert out.descriptors.shape == (20, 32) and np.isfinite(out.descriptors).all()


def test_all_points_identical(object_extractor):
    with pytest.raises(InvalidPointCloudError, match="identical"):
        object_extractor.compute(np.ones((50, 3)))


@pytest.mark.parametrize("kind", ["collinear", "coplanar"])
def test_degenerate_geometry_gives_finite_features(object_extractor, kind):
    t = np.linspace(0, 1, 400)
    rng = np.random.default_rng(0)
    pts = np.c_[t, 2 * t, np.zeros_like(t)] if kind == "collinear" else np.c_[rng.random((400, 2)), np.zeros(400)]
    out = object_extractor.compute(pts, seeds=20)
    assert np.isfinite(out.descriptors).all() and np.isfinite(out.scores).all()
    np.testing.assert_allclose(np.linalg.norm(out.descriptors, axis=1), 1.0, atol=1e-5)


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_non_finite_coordinates_are_rejected_with_their_index(object_extractor, cloud, value):
    bad = cloud.copy()
    bad[17, 1] = value
    with pytest.raises(InvalidPointCloudError, match=r"1 rows with NaN or inf \(first at index 17\)"):
        object_extractor.compute(bad)


def test_non_finite_and_zero_normals(object_extractor, cloud):
    bad = cloud.copy()
    bad[5, 4] = np.nan
    with pytest.raises(InvalidPointCloudError, match="normals contain 1 rows with NaN"):
        object_extractor.compute(bad)
    bad = cloud.copy()
    bad[5, 3:] = 0
    with pytest.raises(InvalidPointCloudError, match="zero-length normals"):
        object_extractor.compute(bad)


def test_dtypes(object_extractor, cloud):
    ref = object_extractor.compute(cloud[:, :3], seeds=SEEDS).descriptors
    f16 = object_extractor.compute(cloud[:, :3].astype(np.float16), seeds=SEEDS)  # accepted, upcast
    assert f16.descriptors.shape == ref.shape
    ints = (cloud[:, :3] * 1000).astype(np.int32)  # e.g. millimetres as integers
    assert object_extractor.replace(patch_radius=300.0).compute(ints, seeds=SEEDS).descriptors.shape == ref.shape
    for dtype in (object, complex, bool):
        with pytest.raises(InvalidPointCloudError, match="numeric dtype"):
            object_extractor.compute(cloud[:, :3].astype(dtype))


@pytest.mark.parametrize("shape", [(100, 2), (100, 4), (100,), (10, 10, 3), (100, 7)])
def test_wrong_shapes(object_extractor, shape):
    with pytest.raises(InvalidPointCloudError, match="shape"):
        object_extractor.compute(np.zeros(shape))


def test_non_contiguous_and_read_only_arrays(object_extractor, cloud):
    ref = object_extractor.compute(cloud, seeds=SEEDS).descriptors
    wide = np.zeros((len(cloud), 12))
    wide[:, ::2] = cloud
    view = wide[:, ::2]
    assert not view.flags.c_contiguous
    np.testing.assert_array_equal(object_extractor.compute(view, seeds=SEEDS).descriptors, ref)
    ro = cloud.copy()
    ro.flags.writeable = False
    np.testing.assert_array_equal(object_extractor.compute(ro, seeds=SEEDS).descriptors, ref)


def test_huge_coordinate_offsets_keep_precision(object_extractor, cloud):
    ref = object_extractor.compute(cloud, seeds=SEEDS)
    far = cloud.copy()
    far[:, :3] += 1e6  # a georeferenced scan
    out = object_extractor.compute(far, seeds=SEEDS)
    np.testing.assert_allclose(out.descriptors, ref.descriptors, atol=1e-4)
    np.testing.assert_allclose(out.keypoints - 1e6, ref.keypoints, atol=1e-6)


def test_seeds_out_of_range_and_duplicated(object_extractor, cloud):
    with pytest.raises(InvalidArgumentError, match=r"seed indices must lie in \[0, 2999\]"):
        object_extractor.compute(cloud, seeds=[0, 3000])
    with pytest.raises(InvalidArgumentError, match="seed indices"):
        object_extractor.compute(cloud, seeds=[-1])
    dup = object_extractor.compute(cloud, seeds=[7, 7, 9])
    np.testing.assert_allclose(dup.descriptors[0], dup.descriptors[1], atol=1e-6)  # float rounding by batch slot


@pytest.mark.parametrize("radius", [0.0, -0.1, np.nan, np.inf, "0.1"])
def test_bad_radius(random_net, radius):
    with pytest.raises(InvalidArgumentError, match="patch_radius"):
        gf.GraphiteExtractor(weights=random_net, patch_radius=radius)


def test_radius_out_of_scale(random_net, cloud):
    with pytest.raises(InvalidArgumentError, match="units right"):
        gf.GraphiteExtractor(weights=random_net, patch_radius=1e9).compute(cloud)
    with pytest.warns(gf.GraphiteWarning, match="exceeds the cloud's bounding-box diagonal"), \
            pytest.warns(gf.GraphiteWarning, match="too dense for patch_radius=5"):
        gf.GraphiteExtractor(weights=random_net, patch_radius=5.0, patch_size=32).compute(cloud, seeds=5)
    with pytest.warns(gf.GraphiteWarning, match="fewer than 4 points"):
        gf.GraphiteExtractor(weights=random_net, patch_radius=1e-6).compute(cloud, seeds=5)


def test_point_cloud_files(tmp_path):
    with pytest.raises(InvalidPointCloudError, match="does not exist"):
        gf.read_point_cloud(tmp_path / "missing.ply")
    (tmp_path / "empty.ply").write_bytes(b"")
    with pytest.raises(InvalidPointCloudError, match="empty"):
        gf.read_point_cloud(tmp_path / "empty.ply")
    (tmp_path / "bad.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\nxx")
    with pytest.raises(InvalidPointCloudError, match="could not be read"):
        gf.read_point_cloud(tmp_path / "bad.ply")
    (tmp_path / "bad.npy").write_bytes(b"\x93NUMPY garbage")
    with pytest.raises(InvalidPointCloudError, match="not a readable .npy"):
        gf.read_point_cloud(tmp_path / "bad.npy")
    (tmp_path / "c.vtk").write_text("v 0 0 0\n")
    with pytest.raises(InvalidPointCloudError, match="unsupported suffix"):
        gf.read_point_cloud(tmp_path / "c.vtk")
    (tmp_path / "c.obj").write_text("v 0 0 0\n")  # a mesh file without faces
    with pytest.raises(InvalidPointCloudError, match="c.obj"):
        gf.read_point_cloud(tmp_path / "c.obj")


def test_registration_never_raises_on_unregistrable_pairs(cloud):
    """A duck against a box far away: register returns a result, assessment says it failed."""
    import trimesh

    box = trimesh.sample.sample_surface(trimesh.creation.box((2.0, 0.2, 0.2)), 2000, seed=0)[0] + 50.0
    result = gf.register(cloud[:, :3], box, 0.05, features="fpfh")
    verdict = gf.assess_registration(cloud[:, :3], box, result, 0.05)
    assert not verdict.success, verdict


def test_bit_identical_across_runs_and_thread_counts(object_extractor, cloud, seen_threads):
    # Explicit counts: the default follows the machine's load, and on a busy machine it is 1
    # whatever torch is set to, so "1 vs 2" would compare 1 with 1. The spy shows what ran: every
    # batch on one torch thread; with two threads asked, batches on the pool's threads (at most two:
    # which of them takes each batch is the scheduler's choice), with one, no pool.
    runs = []
    for n in (1, 2, 2):
        seen_threads.clear()
        runs.append(object_extractor.replace(num_threads=n, batch_size=8).compute(cloud, seeds=SEEDS).descriptors)
        assert set(seen_threads) == {1}
        batch_threads = {name for name in seen_threads.names if name.startswith("graphite-batch")}
        assert (len(batch_threads) == 0) if n == 1 else (1 <= len(batch_threads) <= n), seen_threads.names
    one, two, again = runs
    np.testing.assert_array_equal(one, two)
    np.testing.assert_array_equal(two, again)


def test_many_seeds_are_gathered_in_parts_on_two_threads_with_one_thread_s_patches(object_extractor, cloud, monkeypatch):
    import graphite_features.extractor as extractor_module

    real = extractor_module.gather_patches_at_radii
    parts = []

    def spy(search, points, seeds, *args, **kwargs):
        parts.append((threading.current_thread().name, len(seeds)))
        return real(search, points, seeds, *args, **kwargs)

    monkeypatch.setattr(extractor_module, "gather_patches_at_radii", spy)
    ext = object_extractor.replace(radius_scales=(1.0, 0.75), batch_size=64)
    one = ext.replace(num_threads=1).compute(cloud, seeds="all")
    assert [n for _, n in parts] == [len(cloud)]
    parts.clear()
    two = ext.replace(num_threads=2).compute(cloud, seeds="all")
    assert sorted(n for _, n in parts) == [len(cloud) // 2] * 2
    assert all(name.startswith("graphite-batch") for name, _ in parts)
    for a, b in zip((one.descriptors, one.scores, one.keypoints), (two.descriptors, two.scores, two.keypoints)):
        np.testing.assert_array_equal(a, b)


def test_register_same_transformation_across_runs_and_thread_counts(cloud, object_extractor, seen_threads):
    from conftest import rigid

    T = rigid(seed=8, translation=(0.1, 0.2, -0.3))
    tgt = cloud[:, :3] @ T[:3, :3].T + T[:3, 3]
    results = []
    for n in (1, 2, 1):
        seen_threads.clear()
        results.append(gf.register(cloud[:, :3], tgt, 0.05, features=object_extractor.replace(num_seeds=200), seed=4,
                                   num_threads=n).transformation)
        # With two threads the two clouds are described at once, on one thread each.
        assert set(seen_threads) == {1}
    for r in results[1:]:
        np.testing.assert_array_equal(r, results[0])


def test_error_hierarchy():
    for cls in (InvalidPointCloudError, InvalidArgumentError, WeightsError):
        assert issubclass(cls, gf.GraphiteError) and issubclass(cls, ValueError)
    assert issubclass(WeightsError, RuntimeError)


def test_thread_safety(object_extractor, cloud):
    # A fixed thread count: with the default the count follows the machine's load, and float
    # sums over another count differ in the last bits (test_threads bounds that by 1e-6).
    extractor = object_extractor.replace(num_threads=2)
    serial = [extractor.compute(cloud, seeds=SEEDS[i::4]).descriptors for i in range(4)]
    results = [None] * 4

    def work(i):
        results[i] = extractor.compute(cloud, seeds=SEEDS[i::4]).descriptors

    threads = [threading.Thread(target=work, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for s, r in zip(serial, results):
        np.testing.assert_array_equal(s, r)


_PEAK_CHILD = """
import json, sys
def kib(key):
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith(key + ":"))
setup, operation = sys.argv[1:3]
scope = {}
exec(setup, scope)
before = kib("VmRSS")
with open("/proc/self/clear_refs", "w") as f:
    f.write("5")  # resets VmHWM, the peak RSS, to the current RSS
exec(operation, scope)
print(json.dumps({"before_kib": before, "peak_kib": kib("VmHWM"), "result": scope.get("result")}))
"""


def _peak_growth(setup: str, operation: str) -> tuple[float, object]:
    """Peak RSS an operation adds over the RSS before it, in GiB, and its ``result``: measured in
    a fresh interpreter (the imports and data of ``setup`` and every other test stay out of it),
    with Linux's peak counter reset just before the operation, so a transient peak counts too."""
    proc = subprocess.run([sys.executable, "-c", _PEAK_CHILD, setup, operation], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    return (report["peak_kib"] - report["before_kib"]) / 2**20, report["result"]


_needs_peak_reset = pytest.mark.skipif(not Path("/proc/self/clear_refs").exists(), reason="peak RSS reset is Linux's /proc")


@pytest.mark.slow
@_needs_peak_reset
def test_peak_measure_sees_a_transient_allocation():
    """The measure the 2M-point test relies on: 1 GiB allocated and freed inside the operation
    shows in full (the RSS after it is back down), and an operation that allocates nothing reads ~0."""
    grown, _ = _peak_growth("import numpy as np", "a = np.ones(2**27); del a")
    assert 0.95 < grown < 1.2, grown
    grown, _ = _peak_growth("import numpy as np", "b = 1")
    assert grown < 0.05, grown


@pytest.mark.slow
@_needs_peak_reset
def test_two_million_points_memory_bounded():
    """2M points, 5000 seeds, two threads: the call's own peak RSS stays under 0.75 GiB (batching
    bounds the patches).

    Measured on 2 cores: 0.41 GiB at the default CPU batch of 128 patches with two batches in
    flight (0.36 GiB on one thread: the cloud, its tree and normals, one batch of patches; 0.54
    GiB at batch_size=512); the same call in one pass of all 5000 patches (batch_size=5000)
    peaks at 1.18 GiB, so the bound fails where batching is lost.
    """
    setup = (
        "import numpy as np, torch, graphite_features as gf\n"
        "from graphite_features.network import GraphiteNet\n"
        "torch.manual_seed(1234)\n"
        "ext = gf.GraphiteExtractor(weights=GraphiteNet().eval(), patch_radius=0.15, patch_size=225, num_threads=2)\n"
        "pts = np.random.default_rng(0).random((2_000_000, 3)) * np.array([10.0, 10.0, 0.1])\n"
    )
    grown_gib, shape = _peak_growth(setup, "result = list(ext.compute(pts).descriptors.shape)")
    assert shape == [5000, 32]
    assert grown_gib < 0.75, f"the call's peak RSS grew by {grown_gib:.2f} GiB"


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(arr=hnp.arrays(dtype=st.sampled_from([np.float64, np.float32, np.int64, np.float16]),
                      shape=hnp.array_shapes(min_dims=1, max_dims=3, min_side=0, max_side=40),
                      elements=None))
def test_fuzz_compute_either_works_or_raises_graphite_error(object_extractor, arr):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            out = object_extractor.compute(arr, seeds=5)
        except gf.GraphiteError:
            return
    assert np.isfinite(out.descriptors).all()
    assert ((out.scores >= 0) & (out.scores <= 1)).all()


@settings(max_examples=60, deadline=None)
@given(data=st.binary(max_size=600),
       suffix=st.sampled_from([".ply", ".pcd", ".xyz", ".xyzn", ".pts", ".npy", ".obj", ".stl", ".off"]),
       header=st.sampled_from([b"", b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nend_header\n",
                               b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                               b"property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n",
                               b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",
                               b"# .PCD v0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 2\nHEIGHT 1\nPOINTS 2\nDATA ascii\n",
                               b"\x93NUMPY\x01\x00v\x00{'descr': '<f8', 'fortran_order': False, 'shape': (2, 3), }"]))
def test_fuzz_file_readers(tmp_path_factory, data, suffix, header):
    path = tmp_path_factory.mktemp("fuzz") / f"cloud{suffix}"
    path.write_bytes(header + data)
    try:
        ps = gf.read_point_cloud(path)
    except InvalidPointCloudError:
        return
    assert ps.points.ndim == 2 and ps.points.shape[1] == 3
