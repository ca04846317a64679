#!/bin/bash
# Issue 16: curve.sh's run with the paper's training augmentation in simulation, random crops and rescales of each RGB-D
# view (window side 0.85-1.15 of the image, intrinsics updated), plus proprio noise (1 cm, 3 deg). Resumable.
set -euo pipefail
cd "$(dirname "$0")/../../.."
export PATH=$PWD/.venv/bin:$PATH VIRTUAL_ENV=$PWD/.venv
python scripts/learning_curve.py --task push_button --method act3d_planner --demos demos/push_button_p100v \
    --steps ${STEPS:-1000 2000} --valid-demos demos/push_button_valid_p10v --out runs/push_button/act3d_crops \
    --set 'training.augment.crop_scale=[0.85,1.15]' --set training.augment.proprio_position_std=0.01 \
    --set training.augment.proprio_rotation_std_deg=3 \
    --split train:0:10 --split valid:500000:20 --split test:1000000:20
