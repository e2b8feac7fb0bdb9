#!/usr/bin/env bash
# The fine-tuning stage of the shipped recipe (checkpoints/demo/README.md) for a list of rows, one
# training at a time: each row's config is fine-tuned from the same start (the 1.6 m Model 3,
# checkpoints/demo/framewise_coarse.pt) for FT epochs (760 steps) at lr 5e-4 with seed SEED; rows
# that carry state from frame to frame get the 3-frame burn-in of src/world4v2x/configs/demo.yaml. A row cut
# short by MINUTES (per call) is resumed from its latest.pt by the next call; a finished row is
# exported to OUT/<row>_s<SEED>/<row>.pt and skipped afterwards.
#   ROWS="attfuse cost" SEED=0 MINUTES=60 bash scripts/train_rows.sh
# PRESET=urban: the same recipe on the urban data with the ground truth that remembers (configs
# urban_<row>.yaml, world4v2x the config urban; DATA data/urban, OUT runs/urban):
#   PRESET=urban ROWS="world4v2x framewise attfuse" SEED=0 bash scripts/train_rows.sh
# W4V_PYTHON: an interpreter that already has torch and this package's needs (a CUDA machine's
# python3, with PYTHONPATH=src): used instead of the set-up's .venv. EXTRA: more key=value overrides
# for a new run (say train.num_workers=8 where there are cores to spare).
set -euo pipefail
cd "$(dirname "$0")/.."
if [ -n "${W4V_PYTHON:-}" ]; then
  PY=$W4V_PYTHON
  W="$PY -m world4v2x.cli -q"
else
  bash scripts/setup.sh
  PY=.venv/bin/python
  W=".venv/bin/world4v2x -q"
fi
PRESET=${PRESET:-demo}
case "$PRESET" in
  demo) rows="attfuse cost v2xvit where2comm select2col ermvp confidence_v2x late early w_attention framewise_attention w_cost w_v2xvit"
        out=runs/table1 ;;
  urban) rows="world4v2x framewise attfuse"; out=runs/urban ;;
  *) echo "error: PRESET=$PRESET: expected demo or urban" >&2; exit 2 ;;
esac
ROWS=${ROWS:-$rows}
SEED=${SEED:-0}
FT=${FT:-8}
START=${START:-checkpoints/demo/framewise_coarse.pt}
OUT=${OUT:-$out}
DATA=${DATA:-data/$PRESET}
MINUTES=${MINUTES:-}
EXTRA=${EXTRA:-}
budget=(); [ -n "$MINUTES" ] && budget=(--max-minutes "$MINUTES")
finished() {  # 0 when RUN/latest.pt holds the last step of its schedule
  "$PY" - "$1/latest.pt" <<'PY'
import sys, torch
ck = torch.load(sys.argv[1], map_location="cpu", weights_only=False)
info = (ck.get("extra") or {}).get("train") or ck.get("train") or {}
sys.exit(0 if info and info.get("steps") == info.get("total_steps") else 1)
PY
}
mkdir -p "$OUT"
for name in $ROWS; do
  cfg=${PRESET}_$name; [ "$name" = world4v2x ] && cfg=$PRESET
  # this checkout's own file: the package may be installed (editable) from another checkout,
  # whose configs a bare name would resolve to
  cfg=src/world4v2x/configs/$cfg.yaml
  [ -f "$cfg" ] || { echo "error: row $name: no config $cfg for PRESET=$PRESET" >&2; exit 2; }
  run="$OUT/${name}_s$SEED"
  [ -f "$run/$name.pt" ] && { echo "$name seed $SEED: done ($run/$name.pt)"; continue; }
  # the recipe is the preset's grid: a config still based on a coarse file would train another row
  "$PY" - "$cfg" <<'PY' || exit 2
import sys
from world4v2x.config import load_config
cell, preset = load_config(sys.argv[1]).bev_cell, load_config("src/world4v2x/configs/demo.yaml").bev_cell
if tuple(cell) != tuple(preset):
    sys.exit(f"error: {sys.argv[1]}: BEV cells {cell[0]:g} m, the preset's are {preset[0]:g} m; base it on the "
             "preset's grid (demo.yaml / demo_maxfuse.yaml) before training it with this recipe")
PY
  t0=$(date +%s)
  if [ -f "$run/latest.pt" ] && finished "$run"; then
    :  # trained to its last step already: only the export is missing
  elif [ -f "$run/latest.pt" ]; then
    $W train --resume "$run" "${budget[@]}"
  else
    $W train "$cfg" --out "$run" --force "${budget[@]}" data.root="$DATA" train.init_from="$START" \
        train.epochs="$FT" train.lr=0.0005 train.seed="$SEED" $EXTRA
  fi
  echo "$name seed $SEED: $(( ($(date +%s) - t0) / 60 )) min this call" | tee -a "$OUT/minutes.log"
  if finished "$run"; then
    "$PY" -m world4v2x.engine.export "$run/latest.pt" "$run/$name.pt"
  else
    echo "$name seed $SEED: stopped by the time budget; call again to resume"; exit 3
  fi
done
