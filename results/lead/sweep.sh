#!/bin/bash
# The lead benchmark's cells, one task at a time, each task's episode rows exported to results/lead/episodes/TASK.csv
# as soon as its sweep ends, finished or failed (commit that file then: the store in runs/ does not travel with a
# clone), and the table remade from the committed rows by report.sh after each task.
# Usage: bash results/lead/sweep.sh TASK...
# (openloop_diffusion's cells are not in it yet; add --methods to the sweep line to run them.)
set -euo pipefail
cd "$(dirname "$0")/../.."
[ $# -ge 1 ] || { echo "usage: bash results/lead/sweep.sh TASK... (the tasks of benchmarks/lead.toml)" >&2; exit 2; }
mkdir -p runs/benchmark results/lead/episodes
for task in "$@"; do
  echo "$(date -u +%FT%TZ) $task: sweep (log runs/benchmark/lead_$task.log)"
  rc=0
  .venv/bin/harness sweep benchmarks/lead.toml --tasks "$task" \
    --methods expert act3d_planner chained_diffuser act3d_regression > "runs/benchmark/lead_$task.log" 2>&1 || rc=$?
  # a failed sweep's finished episodes are exported too, so that none is lost with the checkout
  csv=results/lead/episodes/$task.csv
  .venv/bin/harness results export runs/benchmark/lead/results.sqlite "$csv" --tasks "$task"
  [ "$(wc -l < "$csv")" -gt 1 ] || rm "$csv"  # no episode of this task yet: no file, so the table does not name it
  bash results/lead/report.sh
  if [ "$rc" -ne 0 ]; then
    echo "$(date -u +%FT%TZ) $task: the sweep failed (exit $rc; runs/benchmark/lead_$task.log says why); its finished" \
      "episodes (if any) are in $csv; mend, then run this again (the sweep resumes)" >&2
    exit "$rc"
  fi
  echo "$(date -u +%FT%TZ) $task: done; commit results/lead/episodes/$task.csv and the remade table"
done
