#!/bin/bash
# issue 16, curve C: curve A's run with training.rotation_weight=10 (stopped at 1000 steps;
# resumable: add step counts to continue it)
set -e
cd "$(dirname "$0")/../../.."
export PATH=$PWD/.venv/bin:$PATH
python scripts/learning_curve.py --task open_fridge --method act3d_planner --demos demos/open_fridge_p20 \
    --steps 1000 --out runs/dart/act3d_p20_rot10 --split train:0:10 --split valid:500000:10 \
    --set training.rotation_weight=10
harness eval-keyposes --checkpoint runs/dart/act3d_p20_rot10/step_1000 --demos demos/open_fridge_p20 --json
