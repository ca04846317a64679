#!/bin/bash
# The lead benchmark's table from its committed rows. A sweep's store (runs/benchmark/lead/results.sqlite) does not
# travel with a clone, and a new checkout has lost it more than once; so each task's rows are exported as soon as its
# cells finish (`harness results export runs/benchmark/lead/results.sqlite results/lead/episodes/TASK.csv --tasks
# TASK`) and committed, and this table is made from those files alone: they go into a fresh store, then `harness
# report`. A task missing from results/lead/episodes/ has not been rerun since the last store was lost (NOTES.md).
set -euo pipefail
cd "$(dirname "$0")/../.."
export PATH=$PWD/.venv/bin:$PATH VIRTUAL_ENV=$PWD/.venv
store=runs/lead_committed/results.sqlite
rm -f "$store"
mkdir -p "$(dirname "$store")"
harness results import results/lead/episodes/*.csv --into "$store"
tasks=$(cd results/lead/episodes && ls *.csv | sed 's/\.csv$//' | tr '\n' ' ' | sed 's/ $//')
harness report "$store" --out results/lead \
  --title "ChainedDiffuser lead benchmark (six tasks, cpu preset, the learning curves' recipe)" \
  --label "Partial: the tasks whose rows are committed in results/lead/episodes/ ($tasks); the others are being rerun one session at a time (NOTES.md)" \
  --demos 100 \
  --command-line "harness sweep benchmarks/lead.toml --tasks TASK --methods expert act3d_planner chained_diffuser act3d_regression, one task at a time; then bash results/lead/report.sh" \
  --wall "per task in results/lead/NOTES.md"
