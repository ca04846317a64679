#!/bin/bash
# Issue 16: the 100 perturbed open_fridge demos of demos/open_fridge_p100 (same seeds and perturbation: the same
# expert trajectories), plus 3 keyframe views per free keyframe (hand 1 cm / 8 deg off, IK posture noise 0.3 rad). Resumable.
set -euo pipefail
cd "$(dirname "$0")/../../.."
export PATH=$PWD/.venv/bin:$PATH VIRTUAL_ENV=$PWD/.venv
harness demos record --task open_fridge --episodes 100 --out demos/open_fridge_p100v --workers ${WORKERS:-1} \
    --posture-noise 0.3 --pose-noise 0.02 5 --keyframe-views 3 --view-noise 0.01 8 0.3 --json > /dev/null
