# Expert trajectory digests of a source tree: bash results/layout_check/digests.sh TREE OUT
# (PYTHON: the interpreter with the project's packages, default this checkout's .venv)
PY=${PYTHON:-$(pwd)/.venv/bin/python}
cd "$1"
for t in push_button wipe_desk pick_and_lift close_door open_fridge reach_target put_cup_in_cabinet; do
  OMP_NUM_THREADS=1 PYTHONPATH="$1" "$PY" -m harness.cli tasks check --task $t --episodes 3 --json 2>/dev/null \
    | python3 -c "import json,sys; d=json.load(sys.stdin); [print(d['task'], r['seed'], r['success'], r['control_steps'], r['plans'], r['trajectory_digest']) for r in d['per_episode']]"
done > "$2"
