#!/usr/bin/env bash
# Issue 16's "solves the scenes it learned from": the demo-count curve's checkpoints of one task (run.sh; TASK,
# default open_fridge) evaluated in closed loop on training seeds 0-9, which every count's demos include (N demos
# are seeds 0..N-1), default cameras, into runs/demo_curve/$TASK/dN/train_seeds.sqlite (one row per episode; a rerun
# runs only what is missing). Test seeds are not touched.
set -euo pipefail
cd "$(dirname "$0")/../../.."
export PATH=$PWD/.venv/bin:$PATH VIRTUAL_ENV=$PWD/.venv
TASK=${TASK:-open_fridge}
OUT=runs/demo_curve/$TASK
for count in ${COUNTS:-10 20 50}; do
  for method in act3d_planner chained_diffuser; do
    ckpt=$OUT/d$count/checkpoints/$TASK/$method/seed0
    if [ ! -e "$ckpt/config.json" ]; then echo "[train_seeds] $ckpt: not trained yet, skipped" >&2; continue; fi
    harness eval --task "$TASK" --method "$method" --checkpoint "$ckpt" --episodes 10 --seed-start 0 \
      --results "$OUT/d$count/train_seeds.sqlite" --json | tail -1
  done
done
