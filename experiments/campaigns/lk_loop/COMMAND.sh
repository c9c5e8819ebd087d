#!/usr/bin/env bash
# R6 / R5 / R2 fine-tuned with the shipped readout in the loop (issue #34): the half-resolution LK
# level before the refiner (--coarse-lk) and the joint 5-iteration LK after FlowDec
# (--refiner.lk-iterations 5 --refiner.lk-template joint), differentiated through its unrolled
# iterations, FlowDec's own offset supervised too (lambda_start 1).  R6 learns a correction of the
# Hessian W (corrected_hessian, starting at the Hessian W at the shipped gain 0.6037) with ConfDec
# conditioned on the LK result (conf_lk); R5 the same with an isotropic learned W; R2 W = I.
# r6_real's recipe otherwise: 120 train_real sequences (seed 0), 1,000 steps of 4 sequences x 32
# tracks, lr 1.5e-4, 50 warm-up steps, from the shipped weights of the same strategy.
#   usage: COMMAND.sh r6|r5|r2 [seed]        (~35 min each on 2 idle cores)
# Rerun as is after an interruption; snapshot with
#   python -m experiments.campaign snapshot runs/campaign_lk_loop_<name> experiments/campaigns/lk_loop/state_<name>
set -euo pipefail
cd "$(dirname "$0")/../../.."
NAME=${1:?usage: COMMAND.sh r6|r5|r2 [seed]}
SEED=${2:-0}
HERE=experiments/campaigns/lk_loop
TAG=$NAME$([ "$SEED" = 0 ] || echo "_s$SEED")
WORK=${WORK:-runs/campaign_lk_loop_$TAG}
DATA=${DATA:-data/train_real}
LK=(--coarse-lk --refiner.lk-iterations 5 --refiner.lk-template joint)
case "$NAME" in
  r6) ARGS=(--strategy tri_aniso --init-weights kltnet_jax/weights/refiner_tri_aniso.msgpack
            --refiner.lk-weights corrected_hessian --refiner.lk-weight-gain 0.6037 --refiner.conf-lk) ;;
  r5) ARGS=(--strategy tri_iso --init-weights kltnet_jax/weights/refiner_tri_aniso.msgpack --refiner.conf-lk) ;;
  r2) ARGS=(--strategy fixed --init-weights kltnet_jax/weights/refiner_fixed.msgpack) ;;
  *) echo "unknown campaign $NAME (r6, r5 or r2)" >&2; exit 2 ;;
esac
nice -n 5 python -m data_gen --out "$DATA" --preset train_real --sequences 120 --seed 0
if [ -f "$HERE/state_$TAG/MANIFEST.json" ]; then python -m experiments.campaign restore "$HERE/state_$TAG" "$WORK"; fi
exec nice -n 19 kltnet train-refiner --data "$DATA" --workdir "$WORK" "${ARGS[@]}" "${LK[@]}" --seed "$SEED" \
    --sequences-per-step 4 --optim.total-steps 1000 --optim.lr 1.5e-4 --optim.warmup-steps 50
