#!/usr/bin/env bash
# The R2 campaign's VIO rows on the nine sequences of ../vio_nine_sequences_2026-12-17/ (three per
# motion type, three IMU-noise seeds each), beside that folder's R6mix and KLT rows. From the
# repository root on a fresh machine; every step skips what exists.
#   bash experiments/results/vio_r2_nine_sequences_2026-12-24/COMMAND.sh
set -euo pipefail
cd "$(dirname "$0")/../../.."
HERE=experiments/results/vio_r2_nine_sequences_2026-12-24
python -m data_gen --out data/train_mix --preset train_mix --seed 0     # the export's median scale, the gain's calibration
for p in vio vio_fast vio_lowtex; do
  python -m data_gen --out data/${p}3 --preset $p --sequences 3 --seed 0 --format euroc
  [ -e data/$p ] || ln -s ${p}3 data/$p   # seq_00000 is the same sequence; the IMU re-simulation reads data/<p>'s manifest
done
# The campaign's step-8,000 export and its Hessian-W gain (what ../campaign_r2_mix_8000_2026-12-18/ used).
WORK=runs/campaign_r2_mix OUT=runs/campaign_r2_mix_eval
[ -d "$WORK/checkpoints/8000" ] || python -m experiments.campaign restore experiments/campaigns/r2_mix/state "$WORK"
mkdir -p "$OUT" runs/r2vio
if [ ! -f "$OUT/r2.msgpack" ]; then
  python - "$WORK" "$OUT/r2.msgpack" <<'PY'
import sys
from kltnet_jax.train.refiner import export_checkpoint
export_checkpoint(sys.argv[1], sys.argv[2], step=8000)
PY
  python -m experiments.calibrate_lk_weights --data data/train_mix --workdir runs/calibrate_lk --sequences 24 \
      --refiner "$OUT/r2.msgpack" --write
fi
sha256sum "$OUT/r2.msgpack"
# Two readout copies of the export (the LK readout with the learned W, and with the Hessian W).
python -m experiments.lk_sidecars "$OUT/r2.msgpack" --out runs/r2vio --name r2
# seq_00000 of each type is in ../campaign_r2_mix_8000_2026-12-18/vio/ (the same sequences).
for p in vio vio_fast vio_lowtex; do
  for s in seq_00001 seq_00002; do
    for row in R2mix-lk:runs/r2vio/r2_lk.msgpack R2mix-lkH:runs/r2vio/r2_lkH.msgpack; do
      n=${row%%:*}; r=${row#*:}; out=runs/r2vio9/${p}3_$s/$n
      [ -f "$out/metrics.json" ] || kltnet vio data/${p}3/$s --tracker kltnet --refiner "$r" --imu-noise-seeds 0 1 2 --out "$out" > /dev/null
      mkdir -p "$HERE/${p}3_$s/$n" && cp "$out"/metrics.json "$out"/metrics.md "$HERE/${p}3_$s/$n/"
      echo "$(date +%T) ${p}3 $s $n done"
    done
  done
done
python "$HERE/table.py" > "$HERE/table.md"
