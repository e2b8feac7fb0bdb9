#!/usr/bin/env bash
# One call on a lent CUDA machine (its python3 already holds torch and this package's needs): simulate
# the demo data with every core, check the GPU path (benchmarks/gpu_check.py --quick), then fine-tune
# the queued rows one after another with the shipped recipe (scripts/train_rows.sh, checkpoints/demo/
# README.md) and leave under OUT each finished row's exported checkpoint (<row>_s<seed>.pt), the GPU
# check's JSON and one archive of the logs and TensorBoard files (logs.tgz): at most 8 files.
# With EVAL=1 (the default for PRESET=demo) each finished row is also evaluated on Table 1's test
# split (seed 16180, 24 scenarios, simulated here once: TEST_DATA, default data/demo_t1) in both
# settings, and its results.json lands in results.tgz as <row>_s<seed>.json.gz (the form of
# results/demo_t1/), when 2 minutes are left for it.
#   OUT=$OUT QUEUE="cost:2 w_cost:2 framewise:1" bash scripts/gpu_queue.sh
# QUEUE: row:seed items (a row is a config demo_<row>, world4v2x the config demo). PRESET=urban: the
# urban data (simulated here when missing) and its configs urban_<row> (scripts/train_rows.sh).
# LIMIT_S: the seconds the whole call may take (default 540); a row starts only with 3 minutes left
# and is cut by --max-minutes before the limit (a cut row is not exported: the machine does not keep
# it).
# On the CPU, tiny (a rehearsal, not figures):
#   OUT=/tmp/q RUNS=/tmp/qruns W4V_PYTHON=.venv/bin/python CHECK=0 QUEUE="framewise:0" EXTRA="train.max_steps=4" \
#     TEST_DATA=/tmp/q_t1 TEST_SCENARIOS=4 DATA=data/demo bash scripts/gpu_queue.sh   # about 5 min on 2 cores
set -uo pipefail
cd "$(dirname "$0")/.."
t0=$(date +%s)
OUT=${OUT:?set OUT to the folder that comes back}
QUEUE=${QUEUE:?set QUEUE, e.g. QUEUE="cost:2 w_cost:2"}
LIMIT_S=${LIMIT_S:-540}
export PRESET=${PRESET:-demo}
DATA=${DATA:-data/$PRESET}
RUNS=${RUNS:-runs/gpu}
EVAL=${EVAL:-$([ "$PRESET" = demo ] && echo 1 || echo 0)}
TEST_DATA=${TEST_DATA:-data/demo_t1}
TEST_SCENARIOS=${TEST_SCENARIOS:-96}  # split by the simulator's ratios: 24 of them are the test split
export W4V_PYTHON=${W4V_PYTHON:-python3}
export PYTHONPATH=$PWD/src${PYTHONPATH:+:$PYTHONPATH}
PY=$W4V_PYTHON
cores=$(nproc)
logs=$OUT/logs
mkdir -p "$logs" "$RUNS"
left() { echo $(( LIMIT_S - ($(date +%s) - t0) )); }
{
  echo "start $(date -u +%FT%TZ) on $(hostname), $cores cores"
  command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
  "$PY" -c "import torch; print('torch', torch.__version__, 'cuda', torch.cuda.is_available())"
} > "$logs/machine.txt" 2>&1
if [ ! -d "$DATA/train" ]; then
  "$PY" -m world4v2x.cli -q simulate --out "$DATA" --preset "$PRESET" --seed 0 --workers "$cores" > "$logs/simulate.log" 2>&1 \
    || { echo "simulate failed: $logs/simulate.log"; tail -5 "$logs/simulate.log"; }
fi
# the binary cache: 5 min single-process on 2 busy CPU cores; the loader's workers read the PCDs
# fast enough without it, so only on request
[ "${PREPARE:-0}" = 1 ] && "$PY" -m world4v2x.cli -q prepare "$DATA" >> "$logs/simulate.log" 2>&1
echo "data ready after $(( $(date +%s) - t0 )) s" | tee -a "$logs/machine.txt"
if [ "${CHECK:-1}" = 1 ]; then
  timeout "${CHECK_S:-180}" "$PY" benchmarks/gpu_check.py --quick --json "$OUT/gpu_check.json" > "$logs/gpu_check.log" 2>&1
  echo "gpu_check rc=$? after $(( $(date +%s) - t0 )) s" | tee -a "$logs/machine.txt"
fi
workers=$(( cores > 8 ? 6 : 1 ))
for item in $QUEUE; do
  row=${item%%:*}; seed=${item#*:}
  s=$(left)
  [ "$s" -lt 180 ] && { echo "$row seed $seed: not started, $s s left" | tee -a "$logs/machine.txt"; continue; }
  minutes=$(( (s - 60) / 60 ))
  ts=$(date +%s)
  ROWS=$row SEED=$seed MINUTES=$minutes OUT=$RUNS DATA=$DATA EXTRA="train.num_workers=$workers ${EXTRA:-}" \
    bash scripts/train_rows.sh > "$logs/${row}_s$seed.log" 2>&1
  rc=$?
  echo "$row seed $seed: rc=$rc, $(( $(date +%s) - ts )) s" | tee -a "$logs/machine.txt"
  [ -f "$RUNS/${row}_s$seed/$row.pt" ] || continue
  cp "$RUNS/${row}_s$seed/$row.pt" "$OUT/${row}_s$seed.pt"
  [ "$EVAL" = 1 ] || continue
  [ "$(left)" -lt 120 ] && { echo "$row seed $seed: not evaluated, $(left) s left" | tee -a "$logs/machine.txt"; continue; }
  if [ ! -d "$TEST_DATA/test" ]; then
    "$PY" -m world4v2x.cli -q simulate --out "$TEST_DATA" --preset demo --scenarios "$TEST_SCENARIOS" --splits test \
      --seed 16180 --workers "$cores" >> "$logs/simulate.log" 2>&1 || { echo "test split: simulate failed"; continue; }
  fi
  ts=$(date +%s)
  timeout $(( $(left) - 30 )) "$PY" -m world4v2x.cli -q eval "$RUNS/${row}_s$seed/$row.pt" --data "$TEST_DATA" --setting both \
    --out "$RUNS/t1/${row}_s$seed" --force > "$logs/${row}_s${seed}_eval.log" 2>&1
  echo "$row seed $seed: eval rc=$?, $(( $(date +%s) - ts )) s" | tee -a "$logs/machine.txt"
  mkdir -p "$RUNS/results"
  [ -f "$RUNS/t1/${row}_s$seed/results.json" ] && gzip -nc "$RUNS/t1/${row}_s$seed/results.json" > "$RUNS/results/${row}_s$seed.json.gz"
done
[ -d "$RUNS/results" ] && tar czf "$OUT/results.tgz" -C "$RUNS/results" .
# the runs' logs, configs and TensorBoard files (not their optimiser-state checkpoints) in one archive
tar czf "$OUT/logs.tgz" --exclude='*.pt' --exclude=./t1 --exclude=./results -C "$OUT" logs -C "$(cd "$RUNS" && pwd)" .
rm -rf "$logs"
echo "done after $(( $(date +%s) - t0 )) s"
ls -la "$OUT"
