#!/bin/bash
# Issue 16: wipe_desk's keypose head and the weight of its rotation loss. Declared before it ran (session of
# 2026-12-24, 10:51-13:51), after what follows had been seen and nothing of this script had run:
# - The lead's 3000-step head (runs/benchmark/lead) predicts the grasp's yaw within 6 deg of the same value (0 / 180,
#   the tool's y axis in the table plane) in the four traced validation scenes (seeds 500000-500003,
#   runs/wipe_desk/trace_lead), whose sponges lie at 20, 12, -25 and 20 deg; from the recorded observations as from
#   the live ones. The sponge's yaw is drawn within +-30 deg (tasks/wipe_desk.py): the head has not learned it.
#   Its rotation loss stopped falling at ~0.01 from step ~800 of 3000 while the ghost losses kept falling.
# - The head's loss is ghost_1 + ghost_2 + ghost_3 + rotation_weight * |q - q*|^2 + gripper, rotation_weight 1.
#   The public Act3D code's is the three ghost cross-entropies' mean + 10 * the mean squared error over the four
#   quaternion components (its rotation_loss_coeff's default): rotation_weight = 10 / 4 * 3 = 7.5 in our terms.
# The run:
# 1. The lead's recipe for wipe_desk (its 100 demos, linked; 3000 head steps; chained_diffuser's 24000-step denoiser
#    from that head) with training.rotation_weight = 7.5; act3d_planner and chained_diffuser on validation seeds
#    500000-500019, through a spec that extends benchmarks/lead.toml, out runs/wipe_desk/valid_rot7.5.
# 2. Both heads' keypose errors on the 10 plain validation demos (demos/wipe_desk_valid10: seeds 500000-500009),
#    harness eval-keyposes; the lead's head is runs/wipe_desk/valid_h3000's (curve_wipe.sh).
# 3. The rule: lead.toml gives wipe_desk's head rotation_weight = 7.5 if its chained_diffuser solves more of the 20
#    validation seeds than the lead's head's did (1 / 20, curve_wipe.sh at H = 3000); otherwise it keeps 1. Test seeds
#    are not used. Resumable: every sweep keeps what finished; rerun the same command.
set -euo pipefail
cd "$(dirname "$0")/../../.."
export PATH=$PWD/.venv/bin:$PATH VIRTUAL_ENV=$PWD/.venv
TASK=wipe_desk
W=7.5
lead=runs/benchmark/lead
out=runs/$TASK/valid_rot$W
mkdir -p $out/demos
[ -e $out/demos/$TASK ] || ln -s "$PWD/$lead/demos/$TASK" $out/demos/$TASK
cat > $out/spec.toml <<SPEC
# written by results/policy/long_chains/curve_rotation.sh: the lead recipe on validation seeds, rotation_weight $W
extends = "benchmarks/lead.toml"
name = "${TASK}_valid_rot$W"
tasks = ["$TASK"]
methods = ["chained_diffuser", "act3d_planner"]
seed_start = 500000
out = "$out"

[task_overrides.$TASK.act3d_planner]
"training.rotation_weight" = $W

[task_overrides.$TASK.chained_diffuser]
"training.rotation_weight" = $W  # the head's (the denoiser alone trains; the record names the head's recipe)
SPEC
harness sweep $out/spec.toml
for head in runs/$TASK/valid_h3000 $out; do
    harness eval-keyposes --checkpoint $head/checkpoints/$TASK/act3d_planner/seed0 --demos demos/${TASK}_valid10 \
        --out $head/keyposes_valid10.json
done
for head in runs/$TASK/valid_h3000 $out; do
    echo "$head: $(sqlite3 $head/results.sqlite "select group_concat(method || ' ' || k || ' / ' || n, ', ') from (select method, sum(success_once) k, count(*) n from episodes group by method)")"
done
