#!/bin/bash
# Issue 16, curve V: curve P's settings (act3d_planner cpu preset) on demos/open_fridge_p100v: the same 100 perturbed
# demos plus 3 keyframe views per free keyframe. Resumable.
set -euo pipefail
cd "$(dirname "$0")/../../.."
export PATH=$PWD/.venv/bin:$PATH VIRTUAL_ENV=$PWD/.venv
python scripts/learning_curve.py --task open_fridge --method act3d_planner --demos demos/open_fridge_p100v \
    --steps ${STEPS:-1000} --valid-demos demos/open_fridge_valid_p10v --out runs/views/act3d --split train:0:10 --split valid:500000:10
