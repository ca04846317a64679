#!/bin/bash
# Issue 16: chained_diffuser from the act3d_planner head (INIT, default the 3000-step copy, the checkpoint rule's pick), two arms that
# differ only in training.segment_share: 0 (plain batches: ~1/3 of p100v's samples carry a segment) and 0.5 (half
# of each batch from the samples with a segment). Closed loop on training and validation seeds; open-loop segment
# shape on the validation demos (curve.csv's valid_* columns and the eval-keyposes JSON). Resumable.
set -euo pipefail
cd "$(dirname "$0")/../../.."
export PATH=$PWD/.venv/bin:$PATH VIRTUAL_ENV=$PWD/.venv
INIT=${INIT:-runs/push_button/act3d/step_3000}
for share in ${SHARES:-0 0.5}; do
    python scripts/learning_curve.py --task push_button --method chained_diffuser --demos demos/push_button_p100v \
        --steps ${STEPS:-600} --valid-demos demos/push_button_valid_p10v --out runs/push_button/cd_share$share \
        --init-from $INIT --set training.segment_share=$share \
        --split train:0:10 --split valid:500000:20
done
