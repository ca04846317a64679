#!/bin/bash
# Issue 16: 100 perturbed open_fridge demos (the paper's demo count), same perturbation as demos/open_fridge_p20; resumable
set -euo pipefail
cd "$(dirname "$0")/../../.."
export PATH=$PWD/.venv/bin:$PATH VIRTUAL_ENV=$PWD/.venv
harness demos record --task open_fridge --episodes 100 --out demos/open_fridge_p100 --workers 2 \
    --posture-noise 0.3 --pose-noise 0.02 5 --json > /dev/null
