#!/bin/bash
# Issue 16: wipe_desk's head budget, judged by chained_diffuser. The expert's six-lane wipe is one segment (no
# keyframe between the first lane's start and the last lane's end; results/lead/NOTES.md), so act3d_planner, which
# joins keyposes with a straight line, cannot wipe whatever its head learns, and curve_head.sh's rule (act3d_planner's
# validation successes) would read zeros. Declared before it ran:
# 1. The lead cells: `harness sweep benchmarks/lead.toml --tasks wipe_desk --methods act3d_planner chained_diffuser`
#    (the lead's 100 demos, the 3000-step head, chained_diffuser's 6000-step denoiser from it, 20 test episodes each).
# 2. For the head at H = 3000, 6000, 12000 steps (the lead's head trained on: identical config and demos, constant
#    learning rate, so resuming is training on): chained_diffuser with the lead's recipe (6000 denoiser steps from
#    that head) and act3d_planner evaluated on 20 validation seeds (500000-500019), each H through a spec that extends
#    benchmarks/lead.toml with seed_start = 500000 and its own out folder, runs/wipe_desk/valid_hH (the lead's demos
#    linked in; the previous H's head copied in and resumed; at H = 3000 the lead's own two checkpoints).
# 3. The rule: the H whose chained_diffuser solves the most validation seeds; on ties the earliest. Test seeds only in
#    step 1. Resumable: every sweep keeps what finished; rerun the same command.
# Amended before any of it ran (session of 2026-12-24): put_cup_in_cabinet's denoiser needed 24000 steps, not the
# lead's 6000 (curve_denoiser.sh), so wipe_desk's denoiser budget is judged first, under the lead's 3000-step head:
# `TASK=wipe_desk bash curve_denoiser.sh`; then this script with DENOISER_STEPS set to the steps that rule picks
# (default 6000, the lead's), which every H's chained_diffuser gets (the spec's task_steps replace lead.toml's).
# Amended before the heads past 3000 ran (same session): wipe_desk's denoiser curve tied at 0 / 20 validation seeds at
# 6000, 12000 and 24000 steps, and its rule's tie-break (the keyposes' open-loop error) is the same at every step under
# a frozen head, so it fell to the earliest. scripts/learning_curve.py's rule now breaks such ties on the segments'
# open-loop distance to their demo's (5.6, 5.2, 4.1 cm): 24000, which also wiped the most (38-47 of 50 spots in the 4
# validation episodes whose head reached the wipe, against 21-34 in 2 at 6000). Run with DENOISER_STEPS=24000; at
# H = 3000 the curve's own 24000-step denoiser (the same training) was to be taken when it was there.
# Then (same session, H = 3000's validation rows in, nothing past it): wipe_desk's layout changed (the dirt area's
# centre drawn 0.03-0.07 m out, not 0.02-0.12: the far lanes were past the arm's reach, tasks/wipe_desk.py), so the
# lead's wipe_desk demos and cells were remade and this curve starts again on them; lead.toml gives the denoiser
# 24000 steps, so at H = 3000 the lead's own cells are the curve's. The first layout's rows: runs/wipe_desk/
# superseded_area_x_0.02-0.12 (H = 3000: chained_diffuser 0 / 20, act3d_planner 0 / 20).
set -euo pipefail
cd "$(dirname "$0")/../../.."
export PATH=$PWD/.venv/bin:$PATH VIRTUAL_ENV=$PWD/.venv
TASK=wipe_desk
lead=runs/benchmark/lead
harness sweep benchmarks/lead.toml --tasks $TASK --methods act3d_planner chained_diffuser
prev=""
for H in 3000 6000 12000; do
    out=runs/$TASK/valid_h$H
    mkdir -p $out/demos $out/checkpoints/$TASK
    [ -e $out/demos/$TASK ] || ln -s "$PWD/$lead/demos/$TASK" $out/demos/$TASK
    head=$out/checkpoints/$TASK/act3d_planner
    if [ ! -e $head ]; then
        if [ $H = 3000 ]; then  # the lead's head and its chained_diffuser: the same trainings, found complete
            cp -r $lead/checkpoints/$TASK/act3d_planner $lead/checkpoints/$TASK/chained_diffuser $out/checkpoints/$TASK/
        else  # the previous H's head, trained on from where it stopped
            cp -r $prev/checkpoints/$TASK/act3d_planner $out/checkpoints/$TASK/
        fi
    fi
    cat > $out/spec.toml <<EOF
# written by results/policy/long_chains/curve_wipe.sh: the lead recipe on validation seeds, head at $H steps
extends = "benchmarks/lead.toml"
name = "${TASK}_valid_h$H"
tasks = ["$TASK"]
methods = ["chained_diffuser", "act3d_planner"]
seed_start = 500000
out = "$out"
task_steps = { $TASK = { act3d_planner = $H, chained_diffuser = ${DENOISER_STEPS:-6000} } }
EOF
    harness sweep $out/spec.toml
    prev=$out
done
for H in 3000 6000 12000; do
    echo "head $H steps: $(sqlite3 runs/$TASK/valid_h$H/results.sqlite "select group_concat(method || ' ' || k || ' / ' || n, ', ') from (select method, sum(success_once) k, count(*) n from episodes group by method)")"
done
# the curve's table (added after it ran; it reads the three stores only)
python - <<PY
import csv, json, sqlite3
from harness.stats import wilson_interval
with open("results/policy/long_chains/${TASK}_head_curve.csv", "w", newline="") as f:
    out = csv.writer(f)
    out.writerow(["head_steps", "method", "split", "seed_start", "episodes", "successes", "wilson_lo", "wilson_hi", "failures", "checkpoint_hash"])
    for h in (3000, 6000, 12000):
        db = sqlite3.connect(f"runs/$TASK/valid_h{h}/results.sqlite")
        for method, hash_, n, k, first in db.execute("select method, checkpoint_hash, count(*), sum(success_once), min(seed) from episodes group by method, checkpoint_hash order by method"):
            reasons = dict(db.execute("select failure_reason, count(*) from episodes where method = ? and checkpoint_hash = ? and success_once = 0 group by 1", (method, hash_)).fetchall())
            lo, hi = wilson_interval(k, n)
            out.writerow([h, method, "valid", first, n, k, round(lo, 4), round(hi, 4), json.dumps(reasons), hash_])
PY
