"""The installed SDK stands alone: no training, data-generation or benchmark code behind `import graphite_features`."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

import graphite_features

SDK = Path(graphite_features.__file__).parent
DEV_PACKAGES = ("graphite_train", "graphite_bench")


def _python(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)


@pytest.mark.slow
def test_importing_the_sdk_imports_no_training_or_benchmark_module():
    code = ("import sys, graphite_features, graphite_features.cli\n"
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in {'graphite_train', 'graphite_bench'}"
            " or m.startswith(('graphite_features.training', 'graphite_features.evaluation')))\n"
            "print(','.join(bad))")
    result = _python(code)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == ""


def test_no_sdk_module_refers_to_the_repository_data_folder_or_dev_packages():
    for path in SDK.rglob("*.py"):
        text = path.read_text()
        assert "../shared" not in text and "shared/data" not in text, path
        for name in DEV_PACKAGES:
            # the CLI names them only as strings, to delegate `graphite train` / `graphite bench`
            assert f"import {name}" not in text and f"from {name}" not in text, (path, name)


@pytest.mark.slow
def test_train_and_bench_say_what_to_install_when_missing():
    block = ("import sys, importlib.abc\n"
             "class Block(importlib.abc.MetaPathFinder):\n"
             "    def find_spec(self, name, path=None, target=None):\n"
             "        if name.split('.')[0] in {'graphite_train', 'graphite_bench'}:\n"
             "            raise ModuleNotFoundError(f'No module named {name!r}', name=name)\n"
             "sys.meta_path.insert(0, Block())\n"
             "from graphite_features.cli import main\n")
    for command, folder in (("train", "training"), ("bench", "benchmarks")):
        result = _python(block + f"sys.exit(main([{command!r}, '--help']))")
        assert result.returncode == 1
        line = result.stderr.strip()
        assert f"graphite {command}" in line and f"pip install -e ./{folder}" in line and "\n" not in line


def test_train_and_bench_delegate_to_their_packages(capsys):
    from graphite_features.cli import main

    assert main(["train", "--help"]) == 0
    assert "--mesh-dir" in capsys.readouterr().out
    assert main(["bench", "--help"]) == 0
    assert "--data" in capsys.readouterr().out
    assert main(["bench", "--data", "/nonexistent/folder", "-q"]) == 1
    assert "--data" in capsys.readouterr().err


# --- each package owns its code ---------------------------------------------------

ROOT = Path(__file__).resolve().parents[1]
#: The benchmark metrics that moved to graphite_bench.metrics.
BENCH_METRICS = ("euler_errors", "translation_errors", "summarize_object_registration", "inlier_ratio",
                 "feature_match_recall", "symmetric_alignment_error")


def test_no_file_under_training_mentions_the_harness():
    """What `git grep -n graphite_bench training/` checks, over every file (docstrings and data included)."""
    offenders = [str(p.relative_to(ROOT)) for p in (ROOT / "training").rglob("*")
                 if p.is_file() and "__pycache__" not in p.parts and ".egg-info" not in str(p)
                 and "graphite_bench" in p.read_text(encoding="utf-8", errors="replace")]
    assert offenders == []


@pytest.mark.slow
def test_training_imports_neither_the_harness_nor_is_imported_by_the_sdk():
    code = ("import sys, graphite_train, graphite_train.meshes, graphite_train.scenes.dataset, graphite_train.stage2\n"
            "print(','.join(sorted(m for m in sys.modules if m.split('.')[0] == 'graphite_bench')))")
    result = _python(code)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == ""


def test_sdk_metrics_hold_no_benchmark_metric():
    import graphite_features.metrics as sdk
    from graphite_bench import metrics as bench

    for name in BENCH_METRICS:
        assert not hasattr(sdk, name), name
        assert callable(getattr(bench, name)), name
    text = Path(sdk.__file__).read_text()
    for word in ("euler", "feature_match_recall", "inlier", "DCP", "ADD-S"):
        assert word not in text.replace("DCP Euler errors, inlier ratio, feature-match recall, ADD-S", ""), word
    assert set(sdk.__all__) == {"SUCCESS_RRE_DEG", "SUCCESS_RTE", "rotation_error_deg", "translation_error",
                                "relative_pose_errors", "registration_success"}


def test_the_mesh_split_is_package_data_and_the_harness_reads_it():
    train_project = (ROOT / "training" / "pyproject.toml").read_text()
    assert '[tool.setuptools.package-data]' in train_project and 'graphite_train = ["mesh_split.json"]' in train_project
    assert "graphite-bench" not in train_project
    assert '"graphite-train"' in (ROOT / "benchmarks" / "pyproject.toml").read_text()
    for module in ("heldout", "suite"):
        text = (ROOT / "benchmarks" / "graphite_bench" / f"{module}.py").read_text()
        assert "read_mesh_split" in text and "split_meshes" not in text, module
