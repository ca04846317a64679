#!/bin/bash
# Issue 16, curve P: curve A's settings (act3d_planner cpu preset, rotation_weight 1) on 100 perturbed
# open_fridge demos instead of 20: does the demo count make the head robust in closed loop? Resumable.
set -euo pipefail
cd "$(dirname "$0")/../../.."
export PATH=$PWD/.venv/bin:$PATH VIRTUAL_ENV=$PWD/.venv
results/policy/keyframe_views/record_p100.sh
python scripts/learning_curve.py --task open_fridge --method act3d_planner --demos demos/open_fridge_p100 \
    --steps 1000 2000 3000 --out runs/p100/act3d --split train:0:10 --split valid:500000:10
