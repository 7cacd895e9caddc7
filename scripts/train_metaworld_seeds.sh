#!/usr/bin/env bash
# Pools of training seeds 1-3 for `moira bench metaworld --profile standard` (evaluation only).
# Each seed records its own demonstrations (recording seed = training seed), holds out its own fold
# of four tasks (moira.train.metaworld.HELD_OUT_FOLDS), and trains, beside the four specialists and
# the 2,000-step joint adapter, a compute-matched joint adapter (8,000 steps) and a parameter-
# matched one (rank 64). About 7 minutes per seed on one core here (recording ~3, training ~4).
# TEXT_NOISE overrides the training text noise (default: TrainConfig's, chosen on seed 0 by
# scripts/select_metaworld_noise.sh). The shipped seed-0 pool (src/moira/experts/pools/metaworld) is not touched.
set -euo pipefail
cd "$(dirname "$0")/.."
MOIRA="${MOIRA:-.venv/bin/moira}"
for s in ${SEEDS:-1 2 3}; do
  MOIRA_NUM_THREADS=1 "$MOIRA" train metaworld --dataset "runs/data/metaworld-s$s" --record-episodes 12 --seed "$s" \
    --out "runs/pools/metaworld-s$s" --held-out "fold:$s" --baselines compute,params \
    ${TEXT_NOISE:+--text-noise "$TEXT_NOISE"}
done
