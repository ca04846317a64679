#!/bin/bash
# Issue 16: chained_diffuser from curve V's 1000-step keypose head, on the same demos (keyframe views train its keypose
# head only), closed loop on training and validation seeds, open loop on the held-out validation views. Resumable.
set -euo pipefail
cd "$(dirname "$0")/../../.."
export PATH=$PWD/.venv/bin:$PATH VIRTUAL_ENV=$PWD/.venv
python scripts/learning_curve.py --task open_fridge --method chained_diffuser --demos demos/open_fridge_p100v \
    --init-from runs/views/act3d/step_1000 --steps ${STEPS:-600} --out runs/views/cd --split train:0:10 --split valid:500000:10 \
    --valid-demos demos/open_fridge_valid_p10v
