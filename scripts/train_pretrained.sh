#!/usr/bin/env bash
# How checkpoints/demo/{world4v2x,framewise}.pt were made (checkpoints/demo/README.md): Model 3 is
# pre-trained, then every cooperative row is fine-tuned from it with the same length and rate.
# One training at a time (2 CPU cores). PRE / FT: epochs of the two stages (12 / 8 shipped).
# ROWS: the rows to fine-tune (default: world4v2x framewise; add no_som no_tce for Table 2, and
# maxfuse attfuse v2xvit where2comm late early ermvp select2col confidence_v2x cost for Table 1).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
PRE=${PRE:-12}
FT=${FT:-8}
SEED=${SEED:-0}
ROWS=${ROWS:-"world4v2x framewise"}
W=".venv/bin/world4v2x -q"
if [ ! -f data/demo/.world4v2x-demo-complete ]; then
  $W simulate --out data/demo --preset demo --seed 0 --workers 2 --force
  $W prepare data/demo
  echo '{"preset": "demo", "seed": 0, "splits": ["train", "validate", "test"]}' > data/demo/.world4v2x-demo-complete
fi
mkdir -p runs/pretrained
pre=runs/pretrained/framewise_pre_s$SEED
[ -f "$pre/latest.pt" ] || $W train demo_framewise --out "$pre" data.root=data/demo train.epochs="$PRE" train.seed="$SEED"
for name in $ROWS; do
  cfg=demo_$name; [ "$name" = world4v2x ] && cfg=demo
  $W train "$cfg" --out "runs/pretrained/${name}_s$SEED" --force data.root=data/demo train.init_from="$pre/latest.pt" \
      train.epochs="$FT" train.lr=0.0005 train.seed="$SEED"
  .venv/bin/python -m world4v2x.engine.export "runs/pretrained/${name}_s$SEED/latest.pt" "checkpoints/demo/$name.pt"
done
