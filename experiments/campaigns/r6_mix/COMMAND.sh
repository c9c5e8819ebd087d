#!/usr/bin/env bash
# The R6 stage-2 campaign of issue #14: R6 (tri_aniso: anisotropic W, triangulation loss) on the
# 600-sequence train_mix set, 4 sequences x 32 tracks x 24 frames per step, cosine schedule to
# 8,000 steps, training probes on eval2 every 500 steps. Rerun it after any interruption, on this
# machine or a fresh one: data_gen resumes, the tracked snapshot (state/) is restored when the run
# directory is older, and train-refiner resumes exactly. Snapshot before a session ends:
#   python -m experiments.campaign snapshot runs/campaign_r6_mix experiments/campaigns/r6_mix/state
set -euo pipefail
cd "$(dirname "$0")/../../.."
HERE=experiments/campaigns/r6_mix
WORK=${WORK:-runs/campaign_r6_mix}
nice -n 5 python -m data_gen --out data/train_mix --preset train_mix --seed 0     # ~80 min on 2 cores
nice -n 5 python -m data_gen --out data/eval2 --preset eval --sequences 8 --seed 0
if [ -f "$HERE/state/MANIFEST.json" ]; then python -m experiments.campaign restore "$HERE/state" "$WORK"; fi
exec nice -n 19 kltnet train-refiner --data data/train_mix --workdir "$WORK" --strategy tri_aniso \
    --sequences-per-step 4 --optim.total-steps 8000 --probe-data data/eval2 --loop.eval-every 500
