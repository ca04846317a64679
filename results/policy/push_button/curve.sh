#!/bin/bash
# Issue 16: act3d_planner (cpu preset) on demos/push_button_p100v, closed loop on training seeds (0-9), validation
# seeds (500000-500019, the checkpoint rule's) and test seeds (1000000-1000019, reported, never chosen on).
# Resumable: STEPS="500 1000 2000" continues the same run.
set -euo pipefail
cd "$(dirname "$0")/../../.."
export PATH=$PWD/.venv/bin:$PATH VIRTUAL_ENV=$PWD/.venv
python scripts/learning_curve.py --task push_button --method act3d_planner --demos demos/push_button_p100v \
    --steps ${STEPS:-500 1000} --valid-demos demos/push_button_valid_p10v --out runs/push_button/act3d \
    --split train:0:10 --split valid:500000:20 --split test:1000000:20
