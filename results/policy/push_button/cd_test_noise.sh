#!/bin/bash
# Issue 16: the checkpoint rule's pick once the keypose+start-noise arm was in (most validation successes over all four
# chained_diffuser arms: denoiser only with keypose_noise and start_noise [2 cm, 20 deg], 6000 steps, 13/20) on the
# test seeds 1000000-1000019. Resumable.
set -euo pipefail
cd "$(dirname "$0")/../../.."
export PATH=$PWD/.venv/bin:$PATH VIRTUAL_ENV=$PWD/.venv
harness eval --task push_button --method chained_diffuser --checkpoint runs/push_button/cd_do_noise_both/step_6000 \
    --episodes 20 --seed-start 1000000 --results runs/push_button/cd_do_noise_both/results.sqlite --workers 2 --json
