#!/bin/bash
# issue 16, curve A: act3d_planner on 20 DART-style perturbed open_fridge demos (seeds 0-19),
# closed loop on the 10 first training seeds and 10 validation seeds at 1000/2000/3000 steps.
# Ran at commit 2724d27 on the 2-core machine (no GPU); ~25-55 min of training per 1000
# steps there depending on what else ran, ~3 min per 10-episode evaluation.
set -e
cd "$(dirname "$0")/../../.."
export PATH=$PWD/.venv/bin:$PATH
harness demos record --task open_fridge --episodes 20 --out demos/open_fridge_p20 --posture-noise 0.3 --pose-noise 0.02 5 --workers 2
python scripts/learning_curve.py --task open_fridge --method act3d_planner --demos demos/open_fridge_p20 \
    --steps 1000 2000 3000 --out runs/dart/act3d_p20 --split train:0:10 --split valid:500000:10
# open loop on its own training samples, and traced closed loop on training seeds 0-1
for s in 1000 2000 3000; do
  harness eval-keyposes --checkpoint runs/dart/act3d_p20/step_$s --demos demos/open_fridge_p20 --json
done
harness eval --task open_fridge --method act3d_planner --checkpoint runs/dart/act3d_p20/step_3000 --episodes 2 --seed-start 0 \
    --results runs/dart/trace3000.sqlite --trace runs/dart/trace3000 --trace-demos demos/open_fridge_p20 --record runs/dart/rec3000
harness demos inspect runs/dart/rec3000/open_fridge_act3d_planner_v0_s1.mcap --sheet contact_sheet_step3000_s1.png
