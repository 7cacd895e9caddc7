#!/usr/bin/env bash
# Choose the Meta-World text noise (TrainConfig.text_noise) on what the `standard` report does not
# use: training seed 0 (its own demonstrations, recording seed 0), evaluation seed 1000, the dev half
# of the rephrasings. The criterion is fixed in moira/benchmarks/metaworld_noise.py (and
# docs/metaworld/PROTOCOL.md) and was written before any result was seen.
#
# 1. records runs/data/metaworld-s0 (the shipped pool's demonstrations) unless it exists;
# 2. trains one seed-0 pool per grid value into runs/pools/noise-s0-<value> (no compute or parameter
#    baselines; about 1.5-4 minutes each on one core), two at a time;
# 3. evaluates the joint adapter and the oracle specialists of each on every trained task, originals
#    and dev rephrasings, 5 start states each, over 2 worker processes, and writes the choice.
# The shipped pool (src/moira/experts/pools/metaworld) is not touched; the incumbent value's pool is
# checked to be the same bytes.
set -euo pipefail
cd "$(dirname "$0")/.."
MOIRA="${MOIRA:-.venv/bin/moira}"
PY="${PY:-.venv/bin/python}"
GRID="${GRID:-0 0.02 0.04 0.08}"
OUT="${OUT:-docs/metaworld/noise-selection.json}"
DATA=runs/data/metaworld-s0
mkdir -p runs/logs runs/pools
export MOIRA_NUM_THREADS=1
train() {  # $1: text noise
  [ -f "runs/pools/noise-s0-$1/pool.yaml" ] && return 0
  "$MOIRA" train metaworld --dataset "$DATA" --record-episodes 12 --seed 0 --text-noise "$1" \
    --out "runs/pools/noise-s0-$1" > "runs/logs/noise-train-$1.log" 2>&1
}
first=${GRID%% *}
[ -f "$DATA/meta/info.json" ] || train "$first"   # records the demonstrations once, then trains
pids=()
for v in $GRID; do
  train "$v" & pids+=($!)
  if [ "${#pids[@]}" -ge 2 ]; then wait "${pids[0]}"; pids=("${pids[@]:1}"); fi
done
for p in "${pids[@]}"; do wait "$p"; done
"$PY" -m moira.benchmarks.metaworld_noise --grid "$(echo $GRID | tr ' ' ',')" --workers 2 --out "$OUT" \
  --command "scripts/select_metaworld_noise.sh (GRID='$GRID')"
