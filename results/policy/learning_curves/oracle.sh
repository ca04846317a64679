#!/bin/bash
# the expert's keyposes through act3d_planner's execution path, six lead tasks, 5 test episodes each
cd "$(dirname "$0")/../../.."
for t in wipe_desk open_fridge put_cup_in_cabinet close_door push_button pick_and_lift; do
  .venv/bin/harness eval --task $t --method expert_keyposes --episodes 5 --results runs/dart/oracle.sqlite --json 2>/dev/null | tail -1
done
