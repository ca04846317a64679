#!/usr/bin/env bash
# `make ablation SPEC=benchmarks/ablations/NAME.toml`: the ablation sweep (it reuses, or
# first runs, the base benchmark's demos and training for its tasks), then its report in
# results/ablations/NAME. Resumable like the benchmark: rerun to continue. TASKS="a b" runs some of its tasks.
set -euo pipefail
cd "$(dirname "$0")/.."
SPEC=${1:?usage: scripts/ablation.sh benchmarks/ablations/NAME.toml}
HARNESS=.venv/bin/harness
read -r NAME OUT < <(.venv/bin/python -c "import tomllib; s=tomllib.load(open('$SPEC','rb')); print(s['name'], s['out'])")
REPORT=results/ablations/$NAME
TASK_ARGS=()
if [ -n "${TASKS:-}" ]; then TASK_ARGS=(--tasks $TASKS); fi
START=$(date +%s)
STATUS=0
$HARNESS sweep "$SPEC" "${TASK_ARGS[@]}" || STATUS=$?
WALL=$(( $(date +%s) - START ))
$HARNESS report "$OUT/results.sqlite" --out "$REPORT" --title "Ablation: $NAME" \
  --command-line "make ablation SPEC=$SPEC${TASKS:+ TASKS=\"$TASKS\"}"
echo "[ablation] wrote $REPORT/README.md (this run of the sweep: ${WALL} s; the report counts all its runs)"
exit $STATUS
