#!/usr/bin/env bash
# Creates .venv (once) with the CPU build of PyTorch 2.13.0 and this package (editable).
# A GPU user installs the CUDA build of torch into .venv first (see README), or sets
# W4V_TORCH to the pip requirement to use instead of torch==2.13.0.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
stamp=.venv/.w4v-installed
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
  .venv/bin/python -m pip install -q --disable-pip-version-check "${W4V_TORCH:-torch==2.13.0}"
  .venv/bin/python -m pip install -q --disable-pip-version-check -e ".[test]"
  touch "$stamp"
fi
