#!/bin/bash
# Issue 21: harness eval --method remote against the Rust policy server vs --method chained_diffuser in process,
# the lead benchmark's open_fridge checkpoint, the same 10 test episodes, per-macro-step keyposes traced.
set -euo pipefail
cd "$(dirname "$0")/../.."
export PATH=$PWD/.venv/bin:$PATH VIRTUAL_ENV=$PWD/.venv OMP_NUM_THREADS=1
CK=runs/benchmark/lead/checkpoints/open_fridge/chained_diffuser/seed0
out=runs/remote_check; mkdir -p $out
harness eval --task open_fridge --method chained_diffuser --checkpoint $CK --episodes 10 --results $out/results.sqlite --trace $out/trace_local --json > $out/local.json
target/release/policy-server --checkpoint $CK --listen 127.0.0.1:0 --threads 1 > $out/server.out 2> $out/server.err &
srv=$!
sleep 2
addr=$(awk '{print $3}' $out/server.out)
harness eval --task open_fridge --method remote --policy-address $addr --episodes 10 --results $out/results.sqlite --trace $out/trace_remote --json > $out/remote.json
kill $srv
python results/remote_policy/compare.py $out > results/remote_policy/episodes.csv
