#!/bin/bash
# Issue 16: chained_diffuser from the crops head (curve_crops.sh), push_button's recipe (../push_button/
# cd_denoiser_only.sh, the cd_crops_head arm): x0 denoiser trained alone (training.denoiser_only: encoder and head
# frozen), keypose and start noise [2 cm, 20 deg], 6000 steps. Resumable.
set -euo pipefail
cd "$(dirname "$0")/../../.."
export PATH=$PWD/.venv/bin:$PATH VIRTUAL_ENV=$PWD/.venv
python scripts/learning_curve.py --task open_fridge --method chained_diffuser --demos demos/open_fridge_p100v \
    --steps ${STEPS:-6000} --valid-demos demos/open_fridge_valid_p10v --out runs/open_fridge/${OUT:-cd_crops_head} \
    --init-from ${INIT:-runs/open_fridge/act3d_crops/step_3000} --set training.denoiser_only=true \
    --set diffuser.prediction_type=sample --set 'training.keypose_noise=[0.02,20]' --set 'training.start_noise=[0.02,20]' \
    --split train:0:10 --split valid:500000:20 --split test:1000000:20
