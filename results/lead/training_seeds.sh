#!/bin/bash
# "Does it solve the scenes it learned from?": the lead checkpoints of chained_diffuser and act3d_planner evaluated on
# a task's first 10 training seeds (0-9, every one among its 100 demos), in a store of their own so that the test
# table never counts them; the rows exported to results/lead/training_seeds/TASK.csv (commit it) and the counts printed.
# Run it after the task's sweep (results/lead/sweep.sh TASK): it reads runs/benchmark/lead/checkpoints/TASK/M/seed0.
# Usage: bash results/lead/training_seeds.sh TASK...
set -euo pipefail
cd "$(dirname "$0")/../.."
[ $# -ge 1 ] || { echo "usage: bash results/lead/training_seeds.sh TASK... (tasks whose lead sweep has trained them)" >&2; exit 2; }
if [ -n "$(git status --porcelain --untracked-files=no)" ]; then
  echo "tracked files differ from HEAD (git status): commit them first (after a sweep, its remade table), or every" \
    "row here carries the commit with -dirty" >&2
  exit 2
fi
store=runs/benchmark/lead/training_seeds.sqlite
methods="chained_diffuser act3d_planner"
mkdir -p results/lead/training_seeds
for task in "$@"; do
  for method in $methods; do
    ckpt=runs/benchmark/lead/checkpoints/$task/$method/seed0
    [ -d "$ckpt" ] || { echo "$task $method: no checkpoint at $ckpt; run bash results/lead/sweep.sh $task first" >&2; exit 2; }
  done
  for method in $methods; do
    echo "$(date -u +%FT%TZ) $task $method: training seeds 0-9"
    # an episode already in the store is kept, not rerun, so a stopped run resumes
    .venv/bin/harness eval --task "$task" --method "$method" --checkpoint "runs/benchmark/lead/checkpoints/$task/$method/seed0" \
      --episodes 10 --seed-start 0 --results "$store" --workers 2
  done
  .venv/bin/harness results export "$store" "results/lead/training_seeds/$task.csv" --tasks "$task" --methods $methods
done
