"""The gain of the Hessian weights (``RefinerConfig.lk_weights="hessian"``) for a refiner's weights.

    python -m experiments.calibrate_lk_weights --data data/train_mix --workdir runs/calibrate_lk \\
        [--refiner refiner|PATH.msgpack] [--sequences 24] [--out runs/calibrate_lk/gain.json] [--write]

Runs the refiner (its weights, the LK readout, Hessian W at gain 1) over ``--sequences`` training
sequences spread over ``--data`` from their ground-truth start positions and coarse flows (cached
in ``--workdir``, as training does), and prints the gain that moves the median trace of W to the
weights file's ``median_scale``.  ``--write`` records it (4 significant digits) in the weights'
sidecar under ``kltnet_jax.pretrained.HESSIAN_GAIN_KEY``, where ``load_refiner`` and the shipped
``refiner*_hessian`` names read it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--workdir", type=Path, required=True, help="flow cache folder (reused across runs)")
    ap.add_argument(
        "--refiner",
        default="refiner",
        help="shipped refiner name (kltnet_jax.pretrained.PRETRAINED_REFINERS) or an exported .msgpack file",
    )
    ap.add_argument("--sequences", type=int, default=24)
    ap.add_argument("--tracks", type=int, default=64, help="tracks per sequence")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--write", action="store_true", help="record the gain in the weights file's sidecar")
    args = ap.parse_args(argv)
    if not (args.data / "manifest.json").is_file():
        raise SystemExit(f"python -m experiments.calibrate_lk_weights: {args.data} is not a data_gen dataset")

    from kltnet_jax.io import update_params_metadata
    from kltnet_jax.pretrained import (
        HESSIAN_GAIN_KEY,
        LK_READOUT,
        SHIPPED,
        FlowPredictor,
        load_refiner,
        pretrained_refiner,
        read_weights,
    )
    from kltnet_jax.train.refiner import RefinerTrainConfig, SequenceSource, calibrate_lk_weight_gain

    if args.refiner.endswith(".msgpack"):
        path, overrides = Path(args.refiner), dict(LK_READOUT)
    else:
        path, overrides = pretrained_refiner(args.refiner)
    overrides = {**overrides, "lk_weights": "hessian", "lk_weight_gain": 1.0}
    if not overrides.get("lk_iterations"):
        raise SystemExit(f"python -m experiments.calibrate_lk_weights: {args.refiner} has no LK readout")
    if not path.is_file():
        raise SystemExit(f"python -m experiments.calibrate_lk_weights: {path} is not a weights file")
    model, params, meta = load_refiner(path, overrides)
    flow_path = SHIPPED["coarse_flow"]
    flow_sha = read_weights(flow_path)[1]["sha256"]
    cfg = RefinerTrainConfig(data=args.data, workdir=args.workdir, tracks_per_sequence=args.tracks)
    source = SequenceSource(cfg, FlowPredictor.load(flow_path).pair_flow, flow_sha[:16])
    gain, med = calibrate_lk_weight_gain(model, params, source, meta["median_scale"], args.sequences)
    out = {
        "refiner": args.refiner,
        "weights": path.name,
        "median_scale": meta["median_scale"],
        "median_trace_at_gain_1": med,
        "lk_weight_gain": gain,
        "sequences": args.sequences,
        "tracks_per_sequence": args.tracks,
        "data": str(args.data),
        "readout": dataclasses.asdict(model.config),
    }
    print(json.dumps({k: out[k] for k in ("refiner", "median_scale", "median_trace_at_gain_1", "lk_weight_gain")}))
    if args.write:
        record = {
            "gain": float(f"{gain:.4g}"),
            "median_trace_at_gain_1": med,
            "target_median_scale": meta["median_scale"],
            "data": str(args.data),
            "sequences": args.sequences,
            "tracks_per_sequence": args.tracks,
            "readout": {k: overrides[k] for k in ("lk_iterations", "lk_template")},
            "command": "python -m experiments.calibrate_lk_weights "
            + " ".join(argv if argv is not None else sys.argv[1:]),
        }
        written = update_params_metadata(path, {HESSIAN_GAIN_KEY: record})
        print(f"wrote {HESSIAN_GAIN_KEY} = {record['gain']} into {written}")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
