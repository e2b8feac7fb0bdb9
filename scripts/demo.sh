#!/usr/bin/env bash
# The main job: set up, simulate the demo test split, evaluate the shipped World4V2X, its ablations
# and baselines (checkpoints/demo/) sync and async with paired bootstrap intervals, recall by
# visibility and the delay / loss / noise sweeps, write runs/demo/report.md.
# Extra arguments go to `world4v2x demo` (e.g. --train to train the recipe from scratch instead).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-2}
exec .venv/bin/world4v2x demo "$@"
