#!/bin/bash
# Issue 16: record.sh's recipe plus 3 held views per held keyframe (gripper closed, e.g. on the handle: the arm in
# another IK posture, 0.3 rad of noise, the hand moved by a quarter of the views' 1 cm / 8 deg): 100 demos on seeds
# 0-99 and 10 on validation seeds 500000-500009 (held-out open-loop errors). Resumable.
set -euo pipefail
cd "$(dirname "$0")/../../.."
export PATH=$PWD/.venv/bin:$PATH VIRTUAL_ENV=$PWD/.venv
NOISE="--posture-noise 0.3 --pose-noise 0.02 5 --keyframe-views 3 --view-noise 0.01 8 0.3 --held-views 3"
harness demos record --task open_fridge --episodes 100 --out demos/open_fridge_p100vh --workers ${WORKERS:-2} $NOISE --json > /dev/null
harness demos record --task open_fridge --episodes 10 --seed-start 500000 --out demos/open_fridge_valid_p10vh \
    --workers ${WORKERS:-2} $NOISE --json > /dev/null
