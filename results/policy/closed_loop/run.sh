#!/bin/bash
# Issue 16: does training-time augmentation make the keypose head robust to closed loop's shifts?
# open_fridge, the 2 demos of demos/open_fridge (seeds 0, 1), act3d_planner cpu preset, 800 steps,
# without and with augmentation; closed loop on the same two (training) seeds with traces.
set -euo pipefail
cd "$(dirname "$0")/../../.."
export PATH=$PWD/.venv/bin:$PATH VIRTUAL_ENV=$PWD/.venv
AUG=(--set training.augment.proprio_position_std=0.01 --set training.augment.proprio_rotation_std_deg=3
     --set 'training.augment.crop_scale=[0.85,1.15]')
harness train --task open_fridge --method act3d_planner --preset cpu --demos demos/open_fridge --steps 800 --out runs/aug/base --json
harness train --task open_fridge --method act3d_planner --preset cpu --demos demos/open_fridge --steps 800 --out runs/aug/aug "${AUG[@]}" --json
for c in base aug; do
  harness eval --task open_fridge --method act3d_planner --checkpoint runs/aug/$c --episodes 2 --seed-start 0 \
    --results runs/aug/results.sqlite --trace runs/aug/trace_$c --record runs/aug/rec_$c --json
done
