#!/bin/bash
# Issue 16: curve_crops.sh's head (act3d_planner, cpu preset, crops [0.85, 1.15] + proprio noise 1 cm / 3 deg, 3000
# steps) on record_held.sh's demos, which add views of the held states in other arm postures. Declared before it
# ran: held views join the lead recipe if this head solves more validation seeds than the crops head's 5 / 20.
set -euo pipefail
cd "$(dirname "$0")/../../.."
export PATH=$PWD/.venv/bin:$PATH VIRTUAL_ENV=$PWD/.venv
python scripts/learning_curve.py --task open_fridge --method act3d_planner --demos demos/open_fridge_p100vh \
    --steps ${STEPS:-3000} --valid-demos demos/open_fridge_valid_p10vh --out runs/open_fridge/act3d_held \
    --set 'training.augment.crop_scale=[0.85,1.15]' --set training.augment.proprio_position_std=0.01 \
    --set training.augment.proprio_rotation_std_deg=3 \
    --split train:0:10 --split valid:500000:20 --split test:1000000:20
