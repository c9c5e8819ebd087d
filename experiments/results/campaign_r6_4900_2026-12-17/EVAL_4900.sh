#!/usr/bin/env bash
# Held-out evaluation of the campaign's step-4900 R6 export (paper and LK readouts) beside KLT.
# Waits for each eval set's manifest (data_gen writes it at the end).
cd /work/main && . .venv/bin/activate
for e in eval2 eval_fast lowtex; do
  while [ ! -f data/$e/manifest.json ] || pgrep -f "data_gen --out data/$e " > /dev/null; do sleep 30; done
  d=/work/runs/campaign_r6_exports/eval4900_$e
  python -m experiments.seed_from_shipped --out $d --r6 /work/runs/campaign_r6_exports/r6_step4900.msgpack
  nice -n 5 python -m experiments.run --preset cpu --out $d --train-data data/train --eval-data data/$e \
      --flow-weights kltnet_jax/weights/coarse_flow.msgpack --only R6,R6-lk,KLT
done
