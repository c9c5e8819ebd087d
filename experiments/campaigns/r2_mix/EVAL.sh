#!/usr/bin/env bash
# Held-out evaluation of a checkpoint of this campaign, as r6_mix's EVAL.sh: export (median scale
# on its own training data), precision probes of both readouts, and the runner's rows R2 (paper
# readout), R2-lk (LK readout) and OpenCV KLT on eval2 / eval_fast / lowtex; R6 and R6-lk ride
# along, seeded with the r6_mix campaign's shipped weights, so both campaigns are in one table.
#   bash experiments/campaigns/r2_mix/EVAL.sh [STEP] [OUT]     (default: the latest checkpoint)
set -euo pipefail
cd "$(dirname "$0")/../../.."
WORK=${WORK:-runs/campaign_r2_mix}
STEP=${1:-}
OUT=${2:-runs/campaign_r2_mix_eval}
R6=kltnet_jax/weights/refiner_tri_aniso_mix.msgpack
mkdir -p "$OUT"
python -m data_gen --out data/train --preset train --sequences 60 --seed 0
python -m data_gen --out data/eval2 --preset eval --sequences 8 --seed 0
python -m data_gen --out data/eval_fast --preset eval_fast --sequences 8 --seed 0
python -m data_gen --out data/lowtex --preset lowtex --sequences 4 --seed 0
W="$OUT/r2${STEP:+_step$STEP}.msgpack"
python - "$WORK" "$W" "$STEP" <<'PY'
import sys
from kltnet_jax.train.refiner import export_checkpoint
export_checkpoint(sys.argv[1], sys.argv[2], step=int(sys.argv[3]) if sys.argv[3] else None)
PY
kltnet probe-refiner --refiner "$W" --data data/eval2 --sequences 4 --frames 40 --out "$OUT/probe_paper.json"
kltnet probe-refiner --refiner "$W" --lk-iterations 5 --lk-template joint --data data/eval2 --sequences 4 \
    --frames 40 --out "$OUT/probe_lk.json"
for e in eval2 eval_fast lowtex; do
  d="$OUT/rows_$e"
  python -m experiments.seed_from_shipped --out "$d" --r2 "$W" --r6 "$R6"
  python -m experiments.run --preset cpu --out "$d" --train-data data/train --eval-data data/$e \
      --flow-weights kltnet_jax/weights/coarse_flow.msgpack --only R2,R2-lk,R6,R6-lk,KLT
done
