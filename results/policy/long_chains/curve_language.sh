#!/bin/bash
# Issue 16: put_cup_in_cabinet's head with the visual-instruction attention of the public Act3D code
# (ghost.language_layers = 2), as pick_and_lift's (results/policy/pick_and_lift/curve_language.sh). Why: traced on
# validation seeds 500000-500001 with the plain 3000-step head of curve_head.sh (session of 2026-12-24), the head went
# to the wrong door's handle both times: asked for the left door (seed 500000) it grasped the right door's handle (0.3 cm
# from it) and slid that door; asked for the right (500001) it went to the left door's handle (0.3 cm) and moved the
# hand towards the right, pushing the right door's bar open, then turned the hand for the cup (the one roll) and never
# went down to the cup. At 6000 steps (2 / 20 validation seeds; the named door opened in 8 of 20) it still mixes the doors up:
# seed 500002 (left) grasped the right door's handle (0.0 cm) and slid it; 500001 (right) went to the left door's handle
# (0.9 cm) and moved the hand the right door's way; open loop on the 10 validation demos its first keypose (the approach
# to the named door's handle; the handles are 7 cm apart) is 5.0 cm off (median) where the handle, grasp and slide keyposes after it are
# 0.2-0.3 cm off (by_chain.py). So it does not yet read "left" / "right", as pick_and_lift's head did not read the
# colour. This trains the
# lead recipe (the lead's 100 demos, crops + proprio noise, the cpu preset) from scratch with the language layers to
# 3000 and 6000 steps, each evaluated on the same 20 validation seeds and 10 plain validation demos as curve_head.sh.
# Declared before it ran: put_cup_in_cabinet's head (and the denoisers trained under it) takes the language layers if
# its best step count by the learning_curve rule solves more validation seeds than the plain head's best
# (runs/put_cup_in_cabinet/head_curve/curve.csv); the step count is then the one the rule picks. Test seeds are not
# touched here. TASK=put_cup_in_cabinet (default); resumable.
set -euo pipefail
cd "$(dirname "$0")/../../.."
export PATH=$PWD/.venv/bin:$PATH VIRTUAL_ENV=$PWD/.venv
TASK=${TASK:-put_cup_in_cabinet}
valid=demos/${TASK}_valid10  # curve_head.sh records it
python scripts/learning_curve.py --task "$TASK" --method act3d_planner --demos runs/benchmark/lead/demos/$TASK \
    --steps ${STEPS:-3000 6000} --valid-demos $valid --out runs/$TASK/language_curve --workers 1 \
    --set 'training.augment.crop_scale=[0.85,1.15]' \
    --set training.augment.proprio_position_std=0.01 --set training.augment.proprio_rotation_std_deg=3 \
    --set ghost.language_layers=2 \
    --split valid:500000:20
