#!/usr/bin/env bash
# The shipped R6 refiner (`refiner`, 400 steps on `train`) fine-tuned on real image statistics
# (issue #33): 120 `train_real` sequences (training photographs without the probes', shot and
# read noise, vignetting, exposure steps, JPEG; tracks to 1 px of the border), 1,000 more steps
# of 4 sequences x 32 tracks at a third of the learning rate (~35 min on 2 cores). Rerun as is after an interruption; snapshot with
#   python -m experiments.campaign snapshot runs/campaign_r6_real experiments/campaigns/r6_real/state
set -euo pipefail
cd "$(dirname "$0")/../../.."
HERE=experiments/campaigns/r6_real
WORK=${WORK:-runs/campaign_r6_real}
DATA=${DATA:-data/train_real}
nice -n 5 python -m data_gen --out "$DATA" --preset train_real --sequences 120 --seed 0
if [ -f "$HERE/state/MANIFEST.json" ]; then python -m experiments.campaign restore "$HERE/state" "$WORK"; fi
exec nice -n 19 kltnet train-refiner --data "$DATA" --workdir "$WORK" --strategy tri_aniso \
    --init-weights kltnet_jax/weights/refiner_tri_aniso.msgpack \
    --sequences-per-step 4 --optim.total-steps 1000 --optim.lr 1.5e-4 --optim.warmup-steps 50
