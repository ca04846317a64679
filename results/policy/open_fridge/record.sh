#!/bin/bash
# Issue 16: the open_fridge demo sets of this folder, push_button_p100v's recipe (../keyframe_views/record.sh and
# record_valid.sh record the same two folders): 100 DART-style perturbed demos on seeds 0-99 (posture noise 0.3 rad,
# executed poses 2 cm / 5 deg off) plus 3 keyframe views per free keyframe (hand 1 cm / 8 deg off, IK posture noise
# 0.3 rad), and 10 such demos on validation seeds 500000-500009 for held-out open-loop errors. Resumable.
set -euo pipefail
cd "$(dirname "$0")/../../.."
export PATH=$PWD/.venv/bin:$PATH VIRTUAL_ENV=$PWD/.venv
NOISE="--posture-noise 0.3 --pose-noise 0.02 5 --keyframe-views 3 --view-noise 0.01 8 0.3"
harness demos record --task open_fridge --episodes 100 --out demos/open_fridge_p100v --workers ${WORKERS:-2} $NOISE --json > /dev/null
harness demos record --task open_fridge --episodes 10 --seed-start 500000 --out demos/open_fridge_valid_p10v \
    --workers ${WORKERS:-2} $NOISE --json > /dev/null
