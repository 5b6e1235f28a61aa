#!/usr/bin/env bash
# Set up a fresh machine and run one job:  bash scripts/run.sh demo | test | lint | bench
# Installs libusb-1.0 (needed by Open3D's wheel) when missing, creates .venv, installs the
# package with its test extras (CPU torch pinned by .ci/constraints.txt), then runs the job.
set -euo pipefail
cd "$(dirname "$0")/.."
job="${1:-test}"
shift || true

if ! ldconfig -p 2>/dev/null | grep -q "libusb-1.0.so.0"; then
  echo "installing libusb-1.0-0 (needed by open3d)..." >&2
  if [ "$(id -u)" = "0" ]; then SUDO=""; else SUDO="sudo"; fi
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq libusb-1.0-0 >/dev/null
fi

if [ ! -x .venv/bin/python ]; then
  python3 -m venv .venv
fi
# shellcheck disable=SC1091
. .venv/bin/activate
if ! python -c "import graphite_features, graphite_bench, graphite_train, kiss_matcher, torch_geometric, pytest, xdist, ruff, laspy, lazrs, pye57, onnx, onnxruntime" >/dev/null 2>&1; then
  # The SDK with its test extras, plus the repository's benchmark harness and trainer.
  if ! python -m pip install -q --disable-pip-version-check -c .ci/constraints.txt \
      -e ".[test,viz]" -e ./benchmarks -e ./training > .venv/install.log 2>&1; then
    grep -v "^WARNING: Location" .venv/install.log >&2
    echo "pip install failed (log: .venv/install.log)" >&2
    exit 1
  fi
fi
python -c "import graphite_features" # fail here, clearly, if the install did not work

case "$job" in
  test)  python -m pytest -q -n 2 tests "$@" ;;
  lint)  ruff check . ;;
  demo)  graphite demo "$@" ;;
  bench) graphite bench --data ../shared/data "$@" ;;
  *)     echo "usage: bash scripts/run.sh demo|test|lint|bench [args]" >&2; exit 2 ;;
esac
