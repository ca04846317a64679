#!/bin/bash
# How results/leaderboard was made (sessions of 2026-12-19): the lead benchmark's store (open_fridge, push_button),
# the sampler ablation's store, the training-seed check's store and the remote rows of results/remote_policy/run.sh
# (the policy server's; its in-process rows are the lead store's own episodes, so they are left out: a merge refuses
# duplicate rows), copies under folders named for them so the labels say what each run was, then a screenshot of the
# page in headless Chromium. Merging the lead store with
# runs/open_fridge/act3d_held/results.sqlite is refused: both hold the same act3d_planner checkpoint's rows of the
# same episodes.
set -euo pipefail
cd "$(dirname "$0")/../.."
mkdir -p runs/leaderboard_stores/sampler_ablation runs/leaderboard_stores/train_seeds
cp runs/ablations/sampler/results.sqlite runs/leaderboard_stores/sampler_ablation/results.sqlite
cp runs/open_fridge/lead_train_seeds.sqlite runs/leaderboard_stores/train_seeds/results.sqlite
mkdir -p runs/leaderboard_stores/remote_server
rm -f runs/leaderboard_stores/remote_server/results.sqlite
sqlite3 runs/remote_check/results.sqlite ".backup runs/leaderboard_stores/remote_server/results.sqlite"
sqlite3 runs/leaderboard_stores/remote_server/results.sqlite "delete from episodes where method not like 'remote:%'"
.venv/bin/harness leaderboard runs/benchmark/lead/results.sqlite runs/leaderboard_stores/sampler_ablation/results.sqlite \
    runs/leaderboard_stores/train_seeds/results.sqlite runs/leaderboard_stores/remote_server/results.sqlite \
    --out results/leaderboard \
    --title "Leaderboard: the lead benchmark, the sampler ablation, a training-seed check and the policy server"
chromium --headless --no-sandbox --disable-gpu --hide-scrollbars --screenshot=results/leaderboard/screenshot.png \
    --window-size=1100,1500 "file://$PWD/results/leaderboard/index.html"
