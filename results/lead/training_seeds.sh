#!/bin/bash
# "Does it solve the scenes it learned from?": the lead checkpoints of chained_diffuser and act3d_planner evaluated on
# a task's first 10 training seeds (0-9, every one among its 100 demos), in a store of their own so that the test
# table never counts them; the rows exported to results/lead/training_seeds/TASK.csv (commit it) and the counts printed.
# Run it after the task's sweep (results/lead/sweep.sh TASK): it reads runs/benchmark/lead/checkpoints/TASK/M/seed0.
# Usage: bash results/lead/training_seeds.sh TASK...
set -euo pipefail
cd "$(dirname "$0")/../.."
[ $# -ge 1 ] || { echo "usage: bash results/lead/training_seeds.sh TASK... (tasks whose lead sweep has trained them)" >&2; exit 2; }
# the results rows' own provenance (harness.provenance.git_commit) decides what "-dirty" means
if ! .venv/bin/python -c 'import sys; from harness.provenance import git_commit; sys.exit((git_commit() or "").endswith("-dirty"))'; then
  echo "tracked files differ from HEAD (git status): commit them first (after a sweep, its remade table), or every" \
    "row here carries the commit with -dirty" >&2
  exit 2
fi
store=runs/benchmark/lead/training_seeds.sqlite
methods="chained_diffuser act3d_planner"
mkdir -p results/lead/training_seeds
checkpoint() { echo "runs/benchmark/lead/checkpoints/$1/$2/seed0"; }  # the lead sweep's folder for TASK METHOD
for task in "$@"; do
  for method in $methods; do  # every checkpoint first, so a missing one stops the task before any evaluation
    [ -d "$(checkpoint "$task" "$method")" ] || { echo "$task $method: no checkpoint at $(checkpoint "$task" "$method");" \
      "run bash results/lead/sweep.sh $task first" >&2; exit 2; }
  done
  for method in $methods; do
    echo "$(date -u +%FT%TZ) $task $method: training seeds 0-9"
    # an episode already in the store is kept, not rerun, so a stopped run resumes
    .venv/bin/harness eval --task "$task" --method "$method" --checkpoint "$(checkpoint "$task" "$method")" \
      --episodes 10 --seed-start 0 --results "$store" --workers 2
  done
  .venv/bin/harness results export "$store" "results/lead/training_seeds/$task.csv" --tasks "$task" --methods $methods
done
