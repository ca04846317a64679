#!/bin/bash
# Issue 16: 100 DART-style perturbed push_button demos (seeds 0-99; posture noise 0.3 rad, executed poses 2 cm / 5 deg off)
# plus 3 keyframe views per free keyframe (hand 1 cm / 8 deg off, IK posture noise 0.3 rad): open_fridge_p100v's recipe.
# Resumable.
set -euo pipefail
cd "$(dirname "$0")/../../.."
export PATH=$PWD/.venv/bin:$PATH VIRTUAL_ENV=$PWD/.venv
harness demos record --task push_button --episodes 100 --out demos/push_button_p100v --workers ${WORKERS:-2} \
    --posture-noise 0.3 --pose-noise 0.02 5 --keyframe-views 3 --view-noise 0.01 8 0.3 --json > /dev/null
