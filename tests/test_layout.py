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
