#!/usr/bin/env bash
# Held-out evaluation of a checkpoint of this campaign, as r6_mix's EVAL.sh: export, precision
# probes of both readouts, and the runner's rows R2 (paper readout), R2-lk (LK readout), R2-lkH
# (LK readout, Hessian W) and OpenCV KLT on eval2 / eval_fast / lowtex; R6, R6-lk and R6-lkH ride
# along, seeded with the r6_mix
# campaign's shipped weights, so both campaigns are in one table.
#   bash experiments/campaigns/r2_mix/EVAL.sh [STEP] [OUT]     (default: the latest checkpoint)
# ROWS=R2,R2-lk,R2-lkH,KLT skips the R6 rows (on the Intel VM they reproduced r6_mix's evaluation exactly,
# ../../results/campaign_r6_mix_8000_2026-12-17/, and take half the time).
set -euo pipefail
cd "$(dirname "$0")/../../.."
. experiments/campaigns/eval_common.sh
WORK=${WORK:-runs/campaign_r2_mix}
OUT=${2:-runs/campaign_r2_mix_eval}
R6=kltnet_jax/weights/refiner_tri_aniso_mix.msgpack
ROWS=${ROWS:-R2,R2-lk,R2-lkH,R6,R6-lk,R6-lkH,KLT}
eval_export_and_probe "$WORK" "$OUT" r2 "${1:-}"
for e in eval2 eval_fast lowtex; do
  d="$OUT/rows_$e"
  python -m experiments.seed_from_shipped --out "$d" --r2 "$W" --r6 "$R6"
  python -m experiments.run --preset cpu --out "$d" --train-data data/train --eval-data data/$e \
      --flow-weights kltnet_jax/weights/coarse_flow.msgpack --only "$ROWS"
done
