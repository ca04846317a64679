#!/bin/bash
# Issue 16: pick_and_lift's head does not learn which cube the instruction names (validation pre-grasp error 8.3 cm at
# 3000 steps, 8.8 cm at 6000; results/policy/pick_and_lift/README.md). Our keypose head lets the instruction in only as
# context tokens at the origin; the public Act3D code first lets the visual tokens cross-attend to the instruction
# (vis_ins_attn, 2 layers). This trains the lead sweep's act3d_planner recipe (its 87 demos, crops + proprio noise, the
# cpu preset) from scratch with `ghost.language_layers=2` and evaluates it as curve_head.sh did the lead head: 20
# validation seeds closed loop, 10 plain validation demos open loop. Declared before it ran: language layers join the
# lead recipe if this head at 3000 steps solves more validation seeds than the lead head at 3000 (3 / 20) and at least
# as many as the lead head at 6000 (8 / 20); test seeds are not touched here. CHAINED_POLICY_PATH: a build of the crate
# to put first on PYTHONPATH (one built from this tree), when the one in .venv is older.
set -euo pipefail
cd "$(dirname "$0")/../../.."
export PATH=$PWD/.venv/bin:$PATH VIRTUAL_ENV=$PWD/.venv
if [ -n "${CHAINED_POLICY_PATH:-}" ]; then
    export PYTHONPATH=$CHAINED_POLICY_PATH LD_LIBRARY_PATH=$PWD/.venv/lib/python3.11/site-packages/torch/lib
fi
out=runs/pick_and_lift/language_curve
valid=demos/pick_and_lift_valid10  # curve_head.sh records it
python scripts/learning_curve.py --task pick_and_lift --method act3d_planner --demos runs/benchmark/lead/demos/pick_and_lift \
    --steps ${STEPS:-3000} --valid-demos $valid --out $out --workers 1 \
    --set 'training.augment.crop_scale=[0.85,1.15]' \
    --set training.augment.proprio_position_std=0.01 --set training.augment.proprio_rotation_std_deg=3 \
    --set ghost.language_layers=2 \
    --split valid:500000:20
