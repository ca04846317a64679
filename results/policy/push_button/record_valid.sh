#!/bin/bash
# Issue 16: 10 such push_button demos on validation seeds 500000-500009, for held-out open-loop errors
# (harness eval-keyposes; the checkpoint rule's tie-break). Resumable.
set -euo pipefail
cd "$(dirname "$0")/../../.."
export PATH=$PWD/.venv/bin:$PATH VIRTUAL_ENV=$PWD/.venv
harness demos record --task push_button --episodes 10 --seed-start 500000 --out demos/push_button_valid_p10v --workers ${WORKERS:-2} \
    --posture-noise 0.3 --pose-noise 0.02 5 --keyframe-views 3 --view-noise 0.01 8 0.3 --json > /dev/null
