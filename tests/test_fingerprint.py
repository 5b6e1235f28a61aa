"""graphite_bench.fingerprint: the bit-for-bit check used to show a refactor changed no output."""

import numpy as np

from graphite_bench.fingerprint import compare


def test_compare_finds_any_changed_bit(tmp_path):
    a = np.linspace(0, 1, 64, dtype=np.float32).reshape(2, 32)
    np.savez(tmp_path / "a.npz", desc=a, seeds=np.arange(2))
    np.savez(tmp_path / "same.npz", desc=a.copy(), seeds=np.arange(2))
    b = a.copy()
    b[1, 3] = np.nextafter(b[1, 3], np.float32(2))  # one ulp
    np.savez(tmp_path / "b.npz", desc=b, seeds=np.arange(2))
    np.savez(tmp_path / "c.npz", desc=a)
    assert compare(tmp_path / "a.npz", tmp_path / "same.npz") == []
    assert compare(tmp_path / "a.npz", tmp_path / "b.npz") == ["desc: max |difference| 5.96e-08"]
    assert "different arrays" in compare(tmp_path / "a.npz", tmp_path / "c.npz")[0]


def test_compare_names_a_missing_or_unreadable_record(tmp_path):
    import pytest

    from graphite_features.errors import InvalidArgumentError

    np.savez(tmp_path / "a.npz", desc=np.zeros(3))
    (tmp_path / "bad.npz").write_text("not a record")
    with pytest.raises(InvalidArgumentError, match="no fingerprint record"):
        compare(tmp_path / "a.npz", tmp_path / "missing.npz")
    with pytest.raises(InvalidArgumentError, match="not a readable"):
        compare(tmp_path / "a.npz", tmp_path / "bad.npz")
