#!/usr/bin/env bash
# The VIO ablation's rows on the semi-real V1_02 sequence: data_gen frames rendered along the real
# EuRoC V1_02_medium trajectory, with its real IMU (one run per row: there is no noise to redraw).
# From the repository root; every step skips what exists.
#   bash experiments/results/vio_semireal_v102_2026-12-24/COMMAND.sh
set -euo pipefail
cd "$(dirname "$0")/../../.."
python -m data_gen --out data/v102 --preset vio --sequences 1 --seed 0 --format euroc \
    --trajectory ../shared/realdata/euroc_V1_02_medium_imu_gt_40s
python -m experiments.vio_ablation --out runs/vio_v102 --data data/v102/seq_00000 \
    --only KLT,R6-lk,R6-lkH,R6mix-lk,R6mix-lkH,R2-lk
cp runs/vio_v102/vio_ablation.md runs/vio_v102/vio_ablation.json "$(dirname "$0")/"
