#!/bin/bash
# Issue 16: the lead pick_and_lift cell fails (act3d_planner 2 / 20, chained_diffuser 3 / 20 test) and its head does not
# fit the keyposes the scene decides even on its own demos (first keypose 14.5 cm median open-loop error). Is that its
# budget? This continues the lead sweep's own 3000-step head (the identical config, demos and overrides; constant
# learning rate, so resuming is training on) to 6000 steps and evaluates each step count on 20 validation seeds
# (closed loop) and 10 validation demos (open loop). Declared before it ran: the checkpoint rule of
# scripts/learning_curve.py (most validation successes, then the lowest open-loop error, then the earliest); test seeds
# are not touched here.
set -euo pipefail
cd "$(dirname "$0")/../../.."
export PATH=$PWD/.venv/bin:$PATH VIRTUAL_ENV=$PWD/.venv
out=runs/pick_and_lift/head_curve
lead=runs/benchmark/lead/checkpoints/pick_and_lift/act3d_planner/seed0
valid=demos/pick_and_lift_valid10
if [ ! -e $valid ]; then  # plain (unperturbed) demos on the first 10 validation seeds, for the open-loop errors
    harness demos record --task pick_and_lift --episodes 10 --seed-start 500000 --out $valid --workers 1
fi
if [ ! -e $out/step_3000 ]; then  # start from the lead sweep's 3000-step head
    mkdir -p $out
    cp -r $lead $out/train
    cp -r $lead $out/step_3000
fi
python scripts/learning_curve.py --task pick_and_lift --method act3d_planner --demos runs/benchmark/lead/demos/pick_and_lift \
    --steps 3000 6000 --valid-demos $valid --out $out --workers 1 \
    --set 'training.augment.crop_scale=[0.85,1.15]' \
    --set training.augment.proprio_position_std=0.01 --set training.augment.proprio_rotation_std_deg=3 \
    --split valid:500000:20
