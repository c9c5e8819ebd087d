#!/usr/bin/env bash
# R2 at the R6 campaign's budget (the fair R6-vs-R2 comparison of issue #14): strategy 'fixed'
# (W = I, offsets supervised alone), otherwise r6_mix's recipe. Shares r6_mix's flow and gray
# caches (they do not depend on the refiner). Rerun as is after any interruption; snapshot with
#   python -m experiments.campaign snapshot runs/campaign_r2_mix experiments/campaigns/r2_mix/state
set -euo pipefail
cd "$(dirname "$0")/../../.."
HERE=experiments/campaigns/r2_mix
WORK=${WORK:-runs/campaign_r2_mix}
SHARE=${SHARE:-runs/campaign_r6_mix}
nice -n 5 python -m data_gen --out data/train_mix --preset train_mix --seed 0
nice -n 5 python -m data_gen --out data/eval2 --preset eval --sequences 8 --seed 0
if [ -f "$HERE/state/MANIFEST.json" ]; then python -m experiments.campaign restore "$HERE/state" "$WORK"; fi
mkdir -p "$WORK" "$SHARE/flow_cache" "$SHARE/gray_cache"
for c in flow_cache gray_cache; do [ -e "$WORK/$c" ] || ln -s "$(realpath "$SHARE/$c")" "$WORK/$c"; done
exec nice -n 19 kltnet train-refiner --data data/train_mix --workdir "$WORK" --strategy fixed \
    --sequences-per-step 4 --optim.total-steps 8000 --probe-data data/eval2 --loop.eval-every 500
