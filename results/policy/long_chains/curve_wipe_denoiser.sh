#!/bin/bash
# Issue 16: wipe_desk's chained_diffuser under its 6000-step head (curve_wipe.sh's pick) solved 7 / 20 validation
# seeds and 3 / 20 test seeds; 10 of its 17 test failures and 10 of its 13 validation failures wiped 43-49 of the 50
# spots. Rerun with the failure detail that lists the spots left (validation seeds only; runs/wipe_desk/near_miss):
# 21 of the 24 spots left lie 11-14.5 cm out along x, at the dirt area's far edge, and a recorded episode (500010) shows why:
# the sampled wipe segment's far turns reach 15.8, 14.3, 12.4 cm past the area's centre, each lane shorter than the
# last, where the demos' resampled segments (50 poses, the denoiser's target) turn at 18.0-18.2 cm and the near turns
# are right (-19.1, -17.7 cm against -17.6..-17.8). The executor follows what it is given (the TCP reached 19.8 cm
# past the centre on a 20.3 cm command). So the denoiser has not yet fit the wipe's far end; its curve on the task's
# first layout was still falling at 24000 steps (segments 5.6, 5.2, 4.1 cm from their demo's at 6000, 12000, 24000).
# Declared before it ran: the denoiser under the 6000-step head trained on from 24000 to 48000 steps (the lead's
# config, demos and head; constant learning rate, so resuming is training on), 24000 and 48000 each evaluated on the
# 20 validation seeds 500000-500019 and the 10 plain validation demos; scripts/learning_curve.py's rule (most
# validation successes, ties on the segments' open-loop distance to their demo's, then the earliest) picks the lead's
# wipe_desk denoiser budget (act3d_regression's regressor the same recipe, openloop_diffusion chained_diffuser's total).
# Test seeds are not touched. Resumable.
set -euo pipefail
cd "$(dirname "$0")/../../.."
export PATH=$PWD/.venv/bin:$PATH VIRTUAL_ENV=$PWD/.venv
TASK=wipe_desk
out=runs/$TASK/denoiser_h6000
curve=runs/$TASK/valid_h6000/checkpoints/$TASK  # curve_wipe.sh's H = 6000 models (the lead's, copied in)
head=$curve/act3d_planner/seed0
if [ ! -e $out/step_24000 ]; then  # its 24000-step denoiser under that head
    mkdir -p $out
    cp -r $curve/chained_diffuser/seed0 $out/train
    cp -r $curve/chained_diffuser/seed0 $out/step_24000
fi
python scripts/learning_curve.py --task $TASK --method chained_diffuser --demos runs/benchmark/lead/demos/$TASK \
    --steps 24000 ${STEPS:-48000} --valid-demos demos/${TASK}_valid10 --out $out --workers 2 \
    --init-from $head --recipe benchmarks/lead.toml --split valid:500000:20
