#!/usr/bin/env bash
# `make benchmark [PRESET=smoke|cpu|paper]`. Training and evaluation do not exist yet
# (issues 5-8), so the benchmark is the pipeline that does: the doctor, then every built
# task's scripted expert through the executor's action space, as a success table.
#   smoke: 2 episodes per task, written under runs/ (a pipeline check, not a result)
#   cpu:   50 episodes per task, written to results/expert_check.md (committed)
#   paper: 100 episodes per task, written to results/expert_check_paper.md
set -euo pipefail
cd "$(dirname "$0")/.."
PRESET=${1:-smoke}
HARNESS=.venv/bin/harness
case "$PRESET" in
  smoke) EPISODES=2; OUT=runs/smoke/expert_check.md; TITLE="Pipeline check (smoke preset: 2 episodes per task, not a result)";;
  cpu) EPISODES=50; OUT=results/expert_check.md; TITLE="Scripted expert success per task (cpu preset)";;
  paper) EPISODES=100; OUT=results/expert_check_paper.md; TITLE="Scripted expert success per task (paper preset)";;
  *) echo "unknown PRESET '$PRESET'; use smoke, cpu or paper" >&2; exit 2;;
esac
echo "[benchmark] preset $PRESET: doctor, then the expert on $EPISODES episodes of every built task"
$HARNESS doctor
$HARNESS tasks table --episodes "$EPISODES" --out "$OUT" --title "$TITLE"
echo "[benchmark] wrote $OUT"
