#!/bin/bash
# Issue 16: held-out keyframe views: 10 perturbed open_fridge demos on validation seeds 500000-500009 with 3 views per
# free keyframe, for open-loop error on perturbed states no policy trained on (harness eval-keyposes). Resumable.
set -euo pipefail
cd "$(dirname "$0")/../../.."
export PATH=$PWD/.venv/bin:$PATH VIRTUAL_ENV=$PWD/.venv
harness demos record --task open_fridge --episodes 10 --seed-start 500000 --out demos/open_fridge_valid_p10v --workers 1 \
    --posture-noise 0.3 --pose-noise 0.02 5 --keyframe-views 3 --view-noise 0.01 8 0.3 --json > /dev/null
