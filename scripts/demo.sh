#!/usr/bin/env bash
# The main job: set up, simulate the demo dataset, train World4V2X, the frame-wise baseline and
# single-agent detection, evaluate sync and async, write runs/demo/report.md.
# Extra arguments go to `world4v2x demo` (e.g. --pretrained to skip training).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-2}
exec .venv/bin/world4v2x demo "$@"
