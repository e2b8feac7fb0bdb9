#!/usr/bin/env bash
# How checkpoints/demo/*.pt were made: the demo configs trained longer (train.epochs=E, default 16)
# on the demo dataset, then exported without optimiser state. Runs the three trainings in
# parallel with THREADS threads each.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
E=${EPOCHS:-16}
T=${THREADS:-1}
if [ ! -f data/demo/.world4v2x-demo-complete ]; then
  .venv/bin/world4v2x -q simulate --out data/demo --preset demo --seed 0 --workers 2
  .venv/bin/world4v2x -q prepare data/demo
  echo '{"preset": "demo", "seed": 0}' > data/demo/.world4v2x-demo-complete
fi
mkdir -p runs/pretrained
for m in world4v2x:demo framewise:demo_framewise single:demo_single; do
  name=${m%%:*}; cfg=${m##*:}
  OMP_NUM_THREADS=$T .venv/bin/world4v2x -q train "$cfg" --out "runs/pretrained/$name" \
      data.root=data/demo train.epochs="$E" train.eval_every=400 > "runs/pretrained_$name.log" 2>&1 &
done
wait
for name in world4v2x framewise single; do
  .venv/bin/python -m world4v2x.engine.export "runs/pretrained/$name/latest.pt" "checkpoints/demo/$name.pt"
done
