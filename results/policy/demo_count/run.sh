#!/usr/bin/env bash
# Issue 16: closed-loop success against demos per task, the lead benchmark's recipe (benchmarks/lead.toml:
# steps, augmentation, demo perturbation, 20 test episodes) at 10, 50 and 20 demos (in that order: the ends
# first); the 100-demo point is the lead benchmark's own (results/lead/per_task.csv). TASK=push_button by
# default. Resumable: rerun to continue; every finished demo, checkpoint and episode is kept.
set -euo pipefail
cd "$(dirname "$0")/../../.."
TASK=${TASK:-push_button}
OUT=runs/demo_curve/$TASK
.venv/bin/python scripts/demo_curve.py --spec benchmarks/lead.toml --task "$TASK" \
  --methods chained_diffuser act3d_planner --counts ${COUNTS:-10 50 20} --out "$OUT" \
  --reference 100=results/lead/per_task.csv
cp "$OUT/curve.csv" "results/policy/demo_count/${TASK}_curve.csv"
cp "$OUT/curve.png" "results/policy/demo_count/${TASK}_curve.png"
