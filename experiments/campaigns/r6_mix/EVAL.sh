#!/usr/bin/env bash
# Held-out evaluation of a checkpoint of this campaign: export (median scale on its own training
# data), precision probes of both readouts, and the runner's rows R6 (paper readout), R6-lk (the
# LK readout of Tracker.pretrained()), R6-lkH (that readout with the Hessian W) and OpenCV KLT on eval2 / eval_fast / lowtex.
#   bash experiments/campaigns/r6_mix/EVAL.sh [STEP] [OUT]     (default: the latest checkpoint)
set -euo pipefail
cd "$(dirname "$0")/../../.."
. experiments/campaigns/eval_common.sh
WORK=${WORK:-runs/campaign_r6_mix}
OUT=${2:-runs/campaign_r6_mix_eval}
eval_export_and_probe "$WORK" "$OUT" r6 "${1:-}"
for e in eval2 eval_fast lowtex; do
  d="$OUT/rows_$e"
  python -m experiments.seed_from_shipped --out "$d" --r6 "$W"
  python -m experiments.run --preset cpu --out "$d" --train-data data/train --eval-data data/$e \
      --flow-weights kltnet_jax/weights/coarse_flow.msgpack --only R6,R6-lk,R6-lkH,KLT
done
