#!/bin/bash
# Issue 16: does a lower learning rate after the views head's 2000 steps pay? A: 500 more steps at 3e-4 (the
# curve's own rate, resumed from a copy of step 2000); B: 500 steps at 1e-4 (the paper's), initialised from step 2000.
set -euo pipefail
cd "$(dirname "$0")/../../.."
export PATH=$PWD/.venv/bin:$PATH VIRTUAL_ENV=$PWD/.venv
mkdir -p runs/lr
[ -d runs/lr/a ] || cp -r runs/views/act3d/step_2000 runs/lr/a  # arm A resumes a copy of the curve's step 2000 (curve.sh first)
common="--task open_fridge --method act3d_planner --preset cpu --demos demos/open_fridge_p100v --valid-demos demos/open_fridge_valid_p10v"
harness train $common --steps 2500 --out runs/lr/a --json > runs/lr/a.json
harness train $common --steps 500 --init-from runs/views/act3d/step_2000 --set training.learning_rate=0.0001 --out runs/lr/b --json > runs/lr/b.json
