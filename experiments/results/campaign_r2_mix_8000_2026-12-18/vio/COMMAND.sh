# From the repository root, after EVAL.sh (which writes runs/campaign_r2_mix_eval/r2.msgpack) and
# python -m data_gen --out data/vio --preset vio --sequences 1 --seed 0 --format euroc (also vio_fast, vio_lowtex).
# runs/r2vio/r2_lk[H].{msgpack,json}: r2.msgpack with the readout fields set in the sidecar (see README).
for seq in vio vio_fast vio_lowtex; do
  for row in R2mix-lk:runs/r2vio/r2_lk.msgpack R2mix-lkH:runs/r2vio/r2_lkH.msgpack R6mix-lk:refiner_mix R6mix-lkH:refiner_mix_hessian; do
    n=${row%%:*}; r=${row#*:}
    kltnet vio data/$seq/seq_00000 --tracker kltnet --refiner $r --imu-noise-seeds 0 1 2 --out runs/r2vio/$seq/$n > /dev/null 2>&1   # metrics.json/.md copied here
    echo "$(date +%T) $seq $n rc=$?"
  done
done
