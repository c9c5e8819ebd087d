#!/usr/bin/env bash
# The VIO rows of ../README.md. From the repository root, after
#   ROWS=R2,R2-lk,R2-lkH,KLT bash experiments/campaigns/r2_mix/EVAL.sh   (writes runs/campaign_r2_mix_eval/r2.msgpack, gain in r2.json)
#   python -m data_gen --out data/vio --preset vio --sequences 1 --seed 0 --format euroc   (also vio_fast, vio_lowtex)
# Each run's metrics.json / metrics.md were copied into this folder as <sequence>/<row>/.
set -euo pipefail
mkdir -p runs/r2vio
# `kltnet vio --refiner PATH` reads an export as its sidecar describes it: two copies of r2.msgpack
# whose sidecars set only the readout fields (they own no parameters).
python -m experiments.lk_sidecars runs/campaign_r2_mix_eval/r2.msgpack --out runs/r2vio --name r2
for seq in vio vio_fast vio_lowtex; do
  for row in R2mix-lk:runs/r2vio/r2_lk.msgpack R2mix-lkH:runs/r2vio/r2_lkH.msgpack R6mix-lk:refiner_mix R6mix-lkH:refiner_mix_hessian; do
    n=${row%%:*}; r=${row#*:}
    kltnet vio data/$seq/seq_00000 --tracker kltnet --refiner "$r" --imu-noise-seeds 0 1 2 --out runs/r2vio/$seq/$n > /dev/null
    echo "$(date +%T) $seq $n done"
  done
done
