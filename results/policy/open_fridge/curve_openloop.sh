#!/bin/bash
# Issue 16: is openloop_diffusion's 0 / 20 in the lead benchmark its budget? The lead recipe gave it 3000 joint
# steps from scratch, about a third of chained_diffuser's 3000 head + 6000 denoiser steps. This continues the lead
# sweep's own open_fridge checkpoint (the identical config, demos and overrides; constant learning rate, so resuming
# is training on) to 6000 and 9000 steps and evaluates each on 20 validation seeds. Declared before it ran: the
# lead recipe's openloop_diffusion budget becomes the step count the script's checkpoint rule picks (most validation
# successes, then the lowest open-loop validation error, then the earliest), at most 9000 (chained_diffuser's total).
set -euo pipefail
cd "$(dirname "$0")/../../.."
export PATH=$PWD/.venv/bin:$PATH VIRTUAL_ENV=$PWD/.venv
out=runs/open_fridge/openloop_curve
lead=runs/benchmark/lead/checkpoints/open_fridge/openloop_diffusion/seed0
if [ ! -e $out/step_3000 ]; then  # start from the lead sweep's 3000-step checkpoint
    mkdir -p $out
    cp -r $lead $out/train
    cp -r $lead $out/step_3000
fi
python scripts/learning_curve.py --task open_fridge --method openloop_diffusion --demos runs/benchmark/lead/demos/open_fridge \
    --steps 3000 6000 9000 --valid-demos demos/open_fridge_valid_p10vh --out $out \
    --set training.segment_share=1.0 --set 'training.augment.crop_scale=[0.85,1.15]' \
    --set training.augment.proprio_position_std=0.01 --set training.augment.proprio_rotation_std_deg=3 \
    --set diffuser.prediction_type=sample --set diffuser.blend_ends=true \
    --split valid:500000:20
