#!/bin/bash
# Issue 16: close_door's lead chained_diffuser jitters on its short segments (results/lead/NOTES.md, session of
# 2026-12-25, second); does training its denoiser on (6000 -> 12000 steps, under the frozen lead head) help? The
# steps of curve_denoiser.sh with TASK=close_door STEPS=12000, its sweep line left out (run
# `bash results/lead/sweep.sh close_door` first). Rule, declared before it ran: learning_curve.py's (most validation
# successes; ties on the segments' open-loop distance to their demo's, then the earliest). Validation seeds only.
set -euo pipefail
cd "$(dirname "$0")/../../.."
export PATH=$PWD/.venv/bin:$PATH VIRTUAL_ENV=$PWD/.venv
TASK=close_door; out=runs/$TASK/denoiser_curve; lead=runs/benchmark/lead/checkpoints/$TASK; valid=demos/${TASK}_valid10
[ -e $valid ] || harness demos record --task $TASK --episodes 10 --seed-start 500000 --out $valid --workers 2
if [ ! -e $out/step_6000 ]; then mkdir -p $out; cp -r $lead/chained_diffuser/seed0 $out/train; cp -r $lead/chained_diffuser/seed0 $out/step_6000; fi
python scripts/learning_curve.py --task $TASK --method chained_diffuser --demos runs/benchmark/lead/demos/$TASK \
    --steps 6000 12000 --valid-demos $valid --out $out --workers 2 \
    --init-from $lead/act3d_planner/seed0 --recipe benchmarks/lead.toml --split valid:500000:20
