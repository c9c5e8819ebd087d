#!/usr/bin/env bash
# The VIO ablation rerun with the back end's initial LM damping 0.1 (VioConfig.lambda_initial),
# before switching that default (#15). Resumable: finished (sequence, row) folders are reused.
cd /work/main && . .venv/bin/activate
exec nice -n 10 python -m experiments.vio_ablation --out /work/runs/vio_ablation_lam0.1 --seeds 0 1 2 \
  --data data/vio/seq_00000 data/vio_fast/seq_00000 data/vio_lowtex/seq_00000 --lambda-initial 0.1 \
  --only KLT,R6-lk,R2-lk,R6,R2,R1,R6-lkH,R2-lkH,R6-lkW,R2-lkW,N100,N50,N25
