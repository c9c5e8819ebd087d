"""`kltnet train-refiner`: stage-2 training (every option of ``RefinerTrainConfig``), optionally
probing a fixed held-out batch every ``--loop.eval-every`` steps (``kltnet_jax.eval.probes``)."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Annotated

import tyro

from kltnet_jax.train.refiner import RefinerTrainConfig


@dataclasses.dataclass(frozen=True)
class TrainRefinerArgs:
    """Stage 2: train TriPatchRefiner, optionally probing a fixed held-out batch during training."""

    train: Annotated[RefinerTrainConfig, tyro.conf.arg(name="")] = RefinerTrainConfig()
    probe_data: Path | None = None
    """Held-out dataset probed every ``--loop.eval-every`` steps (identical-triplet offset and one
    step from GT, ``kltnet_jax.eval.probes.training_probe``), logged as ``eval/*`` in metrics.jsonl."""
    probe_sequences: int = 2
    """Sequences of ``probe_data`` in the fixed probe batch (cut to ``--seq-len`` frames)."""


def run_train_refiner(args: TrainRefinerArgs):
    from kltnet_jax.train import initialize_distributed
    from kltnet_jax.train.refiner import train_refiner

    cfg = args.train
    eval_fn_for = None
    if args.probe_data is not None:
        if cfg.loop.eval_every == 0:
            raise SystemExit("kltnet train-refiner: --probe-data needs --loop.eval-every N (steps between probes)")
        from kltnet_jax.eval.probes import load_probe_sequences, training_probe
        from kltnet_jax.pretrained import FlowPredictor

        flow = FlowPredictor.load(cfg.flow_weights)
        seqs = load_probe_sequences(args.probe_data, flow.pair_flow, args.probe_sequences, cfg.seq_len)
        eval_fn_for = lambda model: training_probe(model, seqs, flow_scale=flow.model.config.downsample)  # noqa: E731
    initialize_distributed()  # a no-op unless launched as several processes (README)
    res = train_refiner(cfg, eval_fn_for=eval_fn_for)
    print(f"trained {res.steps_run} steps in {res.wall_time_s:.0f} s; weights: {cfg.workdir / 'refiner.msgpack'}")
    return res
