"""graphite_features.viz: off-screen pictures, input checks, and no window without a display."""

from __future__ import annotations

import numpy as np
import pytest

import graphite_features as gf
from graphite_features import viz
from graphite_features.demo import load_sample_pair
from graphite_features.errors import InvalidArgumentError, InvalidPointCloudError

pytest.importorskip("matplotlib")

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def sample():
    src, tgt, gt = load_sample_pair()
    return src[::4], tgt[::4], gt


@pytest.mark.parametrize("view", viz.VIEWS)
def test_plot_registration_writes_a_picture_in_every_view(tmp_path, sample, view):
    src, tgt, gt = sample
    path = viz.plot_registration(src, tgt, gt, tmp_path / "deep" / f"reg_{view}.png", title="t", view=view)
    assert path.read_bytes()[:8] == PNG_MAGIC


def test_plot_registration_accepts_a_registration_result_and_svg(tmp_path, sample):
    import open3d as o3d

    src, tgt, gt = sample
    result = o3d.pipelines.registration.RegistrationResult()
    result.transformation = gt
    path = viz.plot_registration(src, tgt, result, tmp_path / "reg.svg", max_points=500)
    assert path.read_text().lstrip().startswith("<?xml")


def test_auto_view_drops_the_thinnest_axis():
    pts = np.random.default_rng(0).normal(size=(500, 3)) * [3.0, 0.1, 2.0]
    assert viz.auto_view(pts) == "xz"


def test_plot_keypoints_and_descriptor_colors(tmp_path, sample):
    src = sample[0]
    rng = np.random.default_rng(0)
    idx = rng.choice(len(src), 80, replace=False)
    viz.plot_keypoints(src, src[idx], rng.random(80), tmp_path / "kp.png")
    desc = rng.normal(size=(80, 32)).astype(np.float32)
    viz.plot_descriptor_colors(src[idx], desc, tmp_path / "desc.png")
    for name in ("kp.png", "desc.png"):
        assert (tmp_path / name).read_bytes()[:8] == PNG_MAGIC


def test_descriptor_colors_are_rgb_and_follow_similarity():
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=32), rng.normal(size=32)
    desc = np.vstack([a + 0.01 * rng.normal(size=(50, 32)), b + 0.01 * rng.normal(size=(50, 32))])
    rgb = viz.descriptor_colors(desc)
    assert rgb.shape == (100, 3) and rgb.min() >= 0 and rgb.max() <= 1
    within = np.linalg.norm(rgb[:50] - rgb[:50].mean(0), axis=1).mean()
    between = np.linalg.norm(rgb[:50].mean(0) - rgb[50:].mean(0))
    assert between > 5 * within
    assert viz.descriptor_colors(np.ones((4, 32))).shape == (4, 3)  # no spread: mid grey, no crash


@pytest.mark.parametrize("call, match", [
    (lambda p, s: viz.plot_registration(s, s, np.eye(3), p), "transformation"),
    (lambda p, s: viz.plot_registration(s, s, np.eye(4), p, view="side"), "view"),
    (lambda p, s: viz.plot_registration(s, s, np.eye(4), p, max_points=0), "max_points"),
    (lambda p, s: viz.plot_registration(s, s, np.eye(4), p.with_suffix(".xyz")), "picture path"),
    (lambda p, s: viz.plot_keypoints(s, s[:5], np.ones(4), p), "scores"),
    (lambda p, s: viz.plot_keypoints(s, s[:5, :2], np.ones(5), p), "keypoints"),
    (lambda p, s: viz.plot_descriptor_colors(s[:5], np.ones((4, 32)), p), "one row per point"),
    (lambda p, s: viz.plot_descriptor_colors(s[:5], np.full((5, 32), np.nan), p), "finite"),
])
def test_bad_arguments_raise_invalid_argument(tmp_path, sample, call, match):
    with pytest.raises(InvalidArgumentError, match=match):
        call(tmp_path / "x.png", sample[0])
    assert not (tmp_path / "x.png").exists()


def test_empty_cloud_raises_invalid_point_cloud(tmp_path):
    with pytest.raises(InvalidPointCloudError):
        viz.plot_registration(np.zeros((0, 3)), np.ones((5, 3)), np.eye(4), tmp_path / "x.png")


def test_show_open3d_refuses_without_a_display(monkeypatch, sample):
    monkeypatch.setattr(viz.sys, "platform", "linux")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(viz.DisplayError, match="needs a display"):
        viz.show_open3d(sample[0])
    assert issubclass(viz.DisplayError, gf.GraphiteError)
    with pytest.raises(InvalidArgumentError):
        viz.show_open3d()


def test_missing_matplotlib_gives_an_install_hint(monkeypatch, tmp_path, sample):
    import builtins

    real_import = builtins.__import__

    def no_matplotlib(name, *args, **kwargs):
        if name.startswith("matplotlib"):
            raise ImportError("No module named 'matplotlib'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_matplotlib)
    with pytest.raises(ImportError, match=r"graphite-features\[viz\]"):
        viz.plot_keypoints(sample[0], sample[0][:3], np.ones(3), tmp_path / "x.png")
