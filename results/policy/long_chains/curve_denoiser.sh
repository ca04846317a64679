#!/bin/bash
# Issue 16: put_cup_in_cabinet's chained_diffuser solved 0 / 20 test scenes under the 12000-step head that solves
# 7 / 20 with the planner: 19 episodes stopped on the speed check. Open loop on the 10 validation demos
# (`harness eval-keyposes`) the lead's 6000-step denoiser turns too fast between two waypoints in 6% of segments,
# and every one of them is the same segment: the cup approach, where the expert turns the hand 180 deg over ~5 deg
# per waypoint; the sampled segment holds the start rotation, then jumps 33-52 deg in one waypoint near the
# half-way turn (results/policy/long_chains/README.md). Is that the denoiser's budget? The lead's denoiser (its
# recipe, its head, its demos) trained on (constant learning rate, so resuming is training on) to 12000 and 24000
# steps, each evaluated on 20 validation seeds (closed loop) and the 10 plain validation demos (open loop).
# Declared before it ran: scripts/learning_curve.py's rule (most validation successes; the head is frozen, so the
# open-loop keypose tie-break is equal and ties go to the earliest). Test seeds are not touched. Resumable.
# TASK=wipe_desk runs the same curve for wipe_desk's one-segment wipe (under the lead's 3000-step head); its
# validation demos are recorded first if missing.
# Amended after wipe_desk's curve tied at 0 / 20 at every step count (validation seeds only; before anything used it):
# the rule's keypose tie-break is the same at every step under a frozen head, so scripts/learning_curve.py now breaks
# such ties on the segments' open-loop distance to their demo's, then the earliest. put_cup_in_cabinet's pick (11 / 20
# at 24000, the most) is unchanged; wipe_desk's becomes 24000 (segments 5.6, 5.2, 4.1 cm from their demo's).
set -euo pipefail
cd "$(dirname "$0")/../../.."
export PATH=$PWD/.venv/bin:$PATH VIRTUAL_ENV=$PWD/.venv
TASK=${TASK:-put_cup_in_cabinet}
out=runs/$TASK/denoiser_curve
lead=runs/benchmark/lead/checkpoints/$TASK
valid=demos/${TASK}_valid10
harness sweep benchmarks/lead.toml --tasks $TASK --methods chained_diffuser
if [ ! -e $valid ]; then  # plain (unperturbed) demos on the first 10 validation seeds, for the open-loop errors
    harness demos record --task "$TASK" --episodes 10 --seed-start 500000 --out $valid --workers 2
fi
done=$(python -c "import json; print(json.load(open('$lead/chained_diffuser/seed0/config.json'))['steps_done'])")
if [ ! -e $out/step_6000 ] && [ "$done" = 6000 ]; then  # start from the lead sweep's own 6000-step denoiser
    mkdir -p $out
    cp -r $lead/chained_diffuser/seed0 $out/train
    cp -r $lead/chained_diffuser/seed0 $out/step_6000
fi
python scripts/learning_curve.py --task $TASK --method chained_diffuser --demos runs/benchmark/lead/demos/$TASK \
    --steps 6000 ${STEPS:-12000 24000} --valid-demos $valid --out $out --workers 2 \
    --init-from $lead/act3d_planner/seed0 --recipe benchmarks/lead.toml \
    --split valid:500000:20
