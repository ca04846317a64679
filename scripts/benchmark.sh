#!/usr/bin/env bash
# `make benchmark [PRESET=smoke|cpu|paper] [TASKS="a b"]`: the doctor, then one resumable
# sweep (benchmarks/PRESET.toml: demos -> training -> evaluation for every built task and
# every method), then the report. Rerunning continues where a killed run stopped.
#   smoke: tiny everything, a pipeline check; report in runs/benchmark/smoke/report
#   cpu:   the default; report in results/ (results/README.md is the leaderboard)
#   paper: the paper's scale; report in results/paper
#   lead:  the six lead tasks, each method trained with the recipe the curves found to pay; report in results/lead
set -euo pipefail
cd "$(dirname "$0")/.."
PRESET=${1:-smoke}
HARNESS=.venv/bin/harness
case "$PRESET" in
  smoke) REPORT=runs/benchmark/smoke/report; TITLE="Pipeline check (smoke preset)"; LABEL="A pipeline check with tiny models, 1 episode per cell: these numbers are not results.";;
  cpu) REPORT=results; TITLE="ChainedDiffuser benchmark (cpu preset)"; LABEL="";;
  paper) REPORT=results/paper; TITLE="ChainedDiffuser benchmark (paper preset)"; LABEL="";;
  lead) REPORT=results/lead; TITLE="ChainedDiffuser lead benchmark (six tasks, cpu preset, the learning curves' recipe)"; LABEL="";;
  multitask) REPORT=results/multitask; TITLE="One multi-task model for open_fridge and push_button (the lead recipe, 20 demos each)"; LABEL="";;
  *) echo "unknown PRESET '$PRESET'; use smoke, cpu, paper, lead or multitask" >&2; exit 2;;
esac
SPEC=benchmarks/$PRESET.toml
# the spec as the sweep reads it (a spec may take keys from the one it extends), read once: its out folder,
# demos per task and tasks, one per line
FACTS=$(.venv/bin/python - "$SPEC" <<'PY'
import sys
from harness import sweep_plan
try:
    s = sweep_plan.load(sys.argv[1])
except ValueError as e:
    sys.exit(f"error: {e}")
print(s.out, s.demos, " ".join(s.tasks), sep="\n")
PY
)
{ read -r OUT; read -r DEMOS; read -r ALL; } <<<"$FACTS"
TASK_ARGS=()
if [ -n "${TASKS:-}" ]; then TASK_ARGS=(--tasks $TASKS); fi
echo "[benchmark] preset $PRESET: doctor, sweep $SPEC ${TASKS:+(tasks: $TASKS)}, report into $REPORT"
$HARNESS doctor
START=$(date +%s)
STATUS=0
$HARNESS sweep "$SPEC" "${TASK_ARGS[@]}" || STATUS=$?
WALL=$(( $(date +%s) - START ))
# the command that makes the whole store: a run restricted to some tasks resumes a store that
# may hold others from earlier runs, so name every task the store holds (in the spec's order)
STORED=$(.venv/bin/python - "$OUT/results.sqlite" "$ALL" <<'PY'
import sqlite3, sys
store, tasks = sys.argv[1], sys.argv[2].split()
try:
    held = {t for (t,) in sqlite3.connect(store).execute("select distinct task from episodes")}
except sqlite3.Error:
    held = set()
print(" ".join(t for t in tasks if t in held))
PY
)
if [ -n "${TASKS:-}" ] && [ "$STORED" != "$ALL" ]; then CMD="make benchmark PRESET=$PRESET TASKS=\"${STORED:-$TASKS}\""; else CMD="make benchmark PRESET=$PRESET"; fi
$HARNESS report "$OUT/results.sqlite" --out "$REPORT" --title "$TITLE" ${LABEL:+--label "$LABEL"} --demos "$DEMOS" \
  --command-line "$CMD"
echo "[benchmark] wrote $REPORT/README.md (this run of the sweep: ${WALL} s; the report counts all its runs)"
exit $STATUS
