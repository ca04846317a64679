#!/bin/bash
# Issue 16: the checkpoint rule's chained_diffuser (most validation successes over the denoiser-only arms: the x0 denoiser
# at 12000 denoiser-only steps, no keypose noise) on the test seeds act3d_planner's pick was reported on (1000000-1000019).
# Chosen before this ran; nothing is chosen on its result. Resumable.
set -euo pipefail
cd "$(dirname "$0")/../../.."
export PATH=$PWD/.venv/bin:$PATH VIRTUAL_ENV=$PWD/.venv
harness eval --task push_button --method chained_diffuser --checkpoint runs/push_button/cd_denoiser_only/step_12000 \
    --episodes 20 --seed-start 1000000 --results runs/push_button/cd_denoiser_only/results.sqlite --workers 2 --json
