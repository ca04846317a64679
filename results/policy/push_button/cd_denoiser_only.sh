#!/bin/bash
# Issue 16: cd_x0.sh's chained_diffuser (x0 denoiser, from the 3000-step act3d_planner head) trained with
# training.denoiser_only: the encoder and keypose head frozen, each sample's denoiser inputs computed once, so a step
# costs the denoiser alone (~25 ms against ~325 ms for a joint step, harness bench train). Every training sample
# carries a segment here, so segment_share has no effect. Resumable: STEPS="2400 6000" continues the same run.
# OUT (run folder under runs/push_button), EXTRA (more learning_curve.py arguments: --set, --split) and INIT (the head)
# make the other arms, e.g. the keypose + start noise arm from the crops head:
#   OUT=cd_crops_head INIT=runs/push_button/act3d_crops/step_3000 STEPS=6000 EXTRA="--set training.keypose_noise=[0.02,20]
#   --set training.start_noise=[0.02,20] --split test:1000000:20" bash cd_denoiser_only.sh
set -euo pipefail
cd "$(dirname "$0")/../../.."
export PATH=$PWD/.venv/bin:$PATH VIRTUAL_ENV=$PWD/.venv
python scripts/learning_curve.py --task push_button --method chained_diffuser --demos demos/push_button_p100v \
    --steps ${STEPS:-2400} --valid-demos demos/push_button_valid_p10v --out runs/push_button/${OUT:-cd_denoiser_only} \
    --init-from ${INIT:-runs/push_button/act3d/step_3000} --set training.denoiser_only=true --set diffuser.prediction_type=sample \
    --split train:0:10 --split valid:500000:20 ${EXTRA:-}
