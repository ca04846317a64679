#!/bin/bash
# Issue 16: the act3d_planner keypose head that solved push_button (../push_button/curve_crops.sh), on open_fridge:
# cpu preset, random crops and rescales of each RGB-D view (window side 0.85-1.15 of the image, intrinsics updated)
# plus proprio noise (1 cm, 3 deg). AUG=0 trains the same run without augmentation (out: act3d_plain), the paired
# baseline. Resumable: STEPS="2000 3000" continues the same run.
set -euo pipefail
cd "$(dirname "$0")/../../.."
export PATH=$PWD/.venv/bin:$PATH VIRTUAL_ENV=$PWD/.venv
if [ "${AUG:-1}" = 1 ]; then
    OUT=act3d_crops
    SETS=(--set 'training.augment.crop_scale=[0.85,1.15]' --set training.augment.proprio_position_std=0.01
          --set training.augment.proprio_rotation_std_deg=3)
else
    OUT=act3d_plain
    SETS=()
fi
python scripts/learning_curve.py --task open_fridge --method act3d_planner --demos demos/open_fridge_p100v \
    --steps ${STEPS:-3000} --valid-demos demos/open_fridge_valid_p10v --out runs/open_fridge/$OUT "${SETS[@]}" \
    --split train:0:10 --split valid:500000:20 --split test:1000000:20
