#!/usr/bin/env bash
# R3 / R4 / R5 / P-two trained by the runner's cpu preset on the shipped CoarseFlowNet, evaluated
# on eval2, then their VIO rows (3 sequences x 3 IMU noise seeds). Resumable: the runner skips
# finished rows and resumes trainings, vio_ablation skips finished (sequence, row) folders.
set -euo pipefail
cd "$(dirname "$0")/../../.."
OUT=${OUT:-runs}
python -m data_gen --out data/eval2 --preset eval --sequences 8 --seed 0
python -m data_gen --out data/train --preset train --sequences 60 --seed 0
for p in vio vio_fast vio_lowtex; do python -m data_gen --out data/$p --preset $p --sequences 1 --seed 0 --format euroc; done
python -m experiments.run --preset cpu --out "$OUT/abl_cpu_rows" --train-data data/train --eval-data data/eval2 \
    --flow-weights kltnet_jax/weights/coarse_flow.msgpack --only R3,R4,R5,P-two
python -m experiments.vio_ablation --out "$OUT/vio_ablation_runner" --seeds 0 1 2 \
    --data data/vio/seq_00000 data/vio_fast/seq_00000 data/vio_lowtex/seq_00000 \
    --only R3,R4,R5,P-two --runner-out "$OUT/abl_cpu_rows" --runner-train-data data/train
