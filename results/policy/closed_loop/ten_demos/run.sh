#!/bin/bash
# Issue 16: does an act3d_planner head trained on 10 open_fridge demos solve those 10 training scenes in closed loop?
set -euo pipefail
cd "$(dirname "$0")/../../../.."
export PATH=$PWD/.venv/bin:$PATH VIRTUAL_ENV=$PWD/.venv
harness demos record --task open_fridge --episodes 10 --out demos/open_fridge10 --workers 2 --json
harness train --task open_fridge --method act3d_planner --preset cpu --demos demos/open_fridge10 --steps 1000 --out runs/ten/act3d --json
harness eval --task open_fridge --method act3d_planner --checkpoint runs/ten/act3d --episodes 10 --seed-start 0 --workers 2 \
  --results runs/ten/results.sqlite --trace runs/ten/trace --trace-demos demos/open_fridge10 --json
