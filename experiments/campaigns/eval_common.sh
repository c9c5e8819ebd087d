# Shared by the campaigns' EVAL.sh (source it from the repository root): the held-out data, the
# export of a checkpoint (median scale on its own training data), the gain of its Hessian W
# (recorded in the export's sidecar, for the -lkH rows) and the precision probes of both readouts.
# Sets W to the exported weights file.
#   eval_export_and_probe WORKDIR OUT NAME [STEP]
eval_export_and_probe() {
  local work=$1 out=$2 name=$3 step=${4:-}
  mkdir -p "$out"
  python -m data_gen --out data/train --preset train --sequences 60 --seed 0
  python -m data_gen --out data/train_mix --preset train_mix --seed 0
  python -m data_gen --out data/eval2 --preset eval --sequences 8 --seed 0
  python -m data_gen --out data/eval_fast --preset eval_fast --sequences 8 --seed 0
  python -m data_gen --out data/lowtex --preset lowtex --sequences 4 --seed 0
  W="$out/$name${step:+_step$step}.msgpack"
  python - "$work" "$W" "$step" <<'PY'
import sys
from kltnet_jax.train.refiner import export_checkpoint
export_checkpoint(sys.argv[1], sys.argv[2], step=int(sys.argv[3]) if sys.argv[3] else None)
PY
  python -m experiments.calibrate_lk_weights --data data/train_mix --workdir runs/calibrate_lk --sequences 24 \
      --refiner "$W" --write
  kltnet probe-refiner --refiner "$W" --data data/eval2 --sequences 4 --frames 40 --out "$out/probe_paper.json"
  kltnet probe-refiner --refiner "$W" --lk-iterations 5 --lk-template joint --data data/eval2 --sequences 4 \
      --frames 40 --out "$out/probe_lk.json"
}
