#!/bin/bash
# Issue 16: the lead benchmark's two long-chain tasks (put_cup_in_cabinet: ~16-17 keyposes per expert demo;
# wipe_desk: six lanes) failed with the 3000-step head (act3d_planner 0 / 20 test each, results/lead/NOTES.md):
# the first stage of the chain right, the rest never reached. Is that the head's budget? As for pick_and_lift
# (results/policy/pick_and_lift/curve_head.sh): the lead sweep's own cell first (its 100 demos, its 3000-step head
# and that head's 20 test episodes, the lead cell as declared), then the same head trained on (the identical config,
# demos and overrides; constant learning rate, so resuming is training on) to 6000 and 12000 steps, each step count
# evaluated on 20 validation seeds (closed loop) and 10 plain validation demos (open loop). Declared before it ran:
# the checkpoint rule of scripts/learning_curve.py (most validation successes, then the lowest open-loop error, then
# the earliest); test seeds are not touched by the curve. TASK=put_cup_in_cabinet (default), wipe_desk or
# open_fridge; resumable.
# open_fridge (added before it ran, session of 2026-12-24, fourth): its lead head (3000 steps) solves 8 / 10 of its
# training seeds closed loop (act3d_planner; issue 16 asks 9), failing as before at the pull (the grasp's wrist
# 11-13 deg off, results/lead/NOTES.md). `TASK=open_fridge STEPS=6000 bash curve_head.sh`: the same rule on validation
# seeds picks 3000 or 6000, and that pick becomes open_fridge's head budget in lead.toml (the methods under the head
# retrained if it moves); the training seeds (`harness eval ... --episodes 10 --seed-start 0`) are reported for both,
# never a criterion of the rule.
set -euo pipefail
cd "$(dirname "$0")/../../.."
export PATH=$PWD/.venv/bin:$PATH VIRTUAL_ENV=$PWD/.venv
TASK=${TASK:-put_cup_in_cabinet}
STEPS=${STEPS:-6000 12000}
out=runs/$TASK/head_curve
lead=runs/benchmark/lead/checkpoints/$TASK/act3d_planner/seed0
valid=demos/${TASK}_valid10
harness sweep benchmarks/lead.toml --tasks "$TASK" --methods act3d_planner
if [ ! -e $valid ]; then  # plain (unperturbed) demos on the first 10 validation seeds, for the open-loop errors
    harness demos record --task "$TASK" --episodes 10 --seed-start 500000 --out $valid --workers 1
fi
if [ ! -e $out/step_3000 ]; then  # start from the lead sweep's 3000-step head
    mkdir -p $out
    cp -r $lead $out/train
    cp -r $lead $out/step_3000
fi
python scripts/learning_curve.py --task "$TASK" --method act3d_planner --demos runs/benchmark/lead/demos/$TASK \
    --steps 3000 $STEPS --valid-demos $valid --out $out --workers 1 --recipe benchmarks/lead.toml \
    --split valid:500000:20
