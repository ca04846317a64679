#!/bin/bash
# Issue 16: the chained_diffuser checkpoint of cd_crops_head.sh (6000 denoiser-only steps) with diffuser.blend_ends on
# (its sampled segments bent to the held ends instead of jumping onto them; the same weights), open loop on the
# validation demos and closed loop on the validation and training seeds, rows beside the plain ones in the run's store
# (label "chained_diffuser diffuser.blend_ends=true"). SPLITS="test:1000000:20" adds the test seeds. Resumable.
set -euo pipefail
cd "$(dirname "$0")/../../.."
export PATH=$PWD/.venv/bin:$PATH VIRTUAL_ENV=$PWD/.venv
RUN=runs/open_fridge/${OUT:-cd_crops_head}
CKPT=$RUN/step_${STEP:-6000}
for b in "" "--blend-ends"; do
    harness eval-keyposes --checkpoint $CKPT --demos demos/open_fridge_valid_p10v $b --json | tail -1 > $RUN/openloop${b:+_blend}.json
done
for split in ${SPLITS:-valid:500000:20 train:0:10}; do
    IFS=: read -r name start n <<< "$split"
    harness eval --task open_fridge --method chained_diffuser --checkpoint $CKPT --episodes $n --seed-start $start \
        --results $RUN/results.sqlite --workers 2 --blend-ends --json | tail -1
done
