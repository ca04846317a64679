#!/bin/bash
# Issue 16: cd_share.sh's chained_diffuser (from the 3000-step head, segment_share 0.5) with the denoiser predicting
# the clean segment (diffuser.prediction_type=sample, x0) instead of the noise (the cpu preset's epsilon), which an
# earlier session found to learn faster (results/policy/README.md). Resumable.
set -euo pipefail
cd "$(dirname "$0")/../../.."
export PATH=$PWD/.venv/bin:$PATH VIRTUAL_ENV=$PWD/.venv
python scripts/learning_curve.py --task push_button --method chained_diffuser --demos demos/push_button_p100v \
    --steps ${STEPS:-600} --valid-demos demos/push_button_valid_p10v --out runs/push_button/cd_x0 \
    --init-from runs/push_button/act3d/step_3000 --set training.segment_share=0.5 --set diffuser.prediction_type=sample \
    --split train:0:10 --split valid:500000:20
