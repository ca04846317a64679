#!/bin/bash
# How results/leaderboard was made (session of 2026-12-19): the lead benchmark's store of open_fridge, the sampler
# ablation's store and the training-seed check's store (copies under folders named for them, so the labels say what
# each run was), then a screenshot of the page in headless Chromium. Merging the lead store with
# runs/open_fridge/act3d_held/results.sqlite is refused: both hold the same act3d_planner checkpoint's rows of the
# same episodes.
set -euo pipefail
cd "$(dirname "$0")/../.."
mkdir -p runs/leaderboard_stores/sampler_ablation runs/leaderboard_stores/train_seeds
cp runs/ablations/sampler/results.sqlite runs/leaderboard_stores/sampler_ablation/results.sqlite
cp runs/open_fridge/lead_train_seeds.sqlite runs/leaderboard_stores/train_seeds/results.sqlite
.venv/bin/harness leaderboard runs/benchmark/lead/results.sqlite runs/leaderboard_stores/sampler_ablation/results.sqlite \
    runs/leaderboard_stores/train_seeds/results.sqlite --out results/leaderboard \
    --title "Leaderboard: the lead benchmark, the sampler ablation and a training-seed check (open_fridge)"
chromium --headless --no-sandbox --disable-gpu --hide-scrollbars --screenshot=results/leaderboard/screenshot.png \
    --window-size=1100,1500 "file://$PWD/results/leaderboard/index.html"
