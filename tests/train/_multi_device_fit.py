"""Run by test_parallel.py in a subprocess with several forced host devices (XLA_FLAGS must be set
before JAX starts): trains each stage for a few steps on 1 device and on all of them, prints JSON."""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import jax
import numpy as np

# The test suite's guard (tests/conftest.py), process-wide: it reaches the prefetch thread too.
jax.config.update("jax_numpy_rank_promotion", "raise")

import data_gen as dg  # noqa: E402
from kltnet_jax.models import CoarseFlowConfig  # noqa: E402
from kltnet_jax.train import LoopConfig, OptimConfig, _loop, read_metrics  # noqa: E402
from kltnet_jax.train import flow as flow_training  # noqa: E402
from kltnet_jax.train import refiner as refiner_training  # noqa: E402
from kltnet_jax.train.flow import FlowTrainConfig, train_flow  # noqa: E402
from kltnet_jax.train.refiner import RefinerTrainConfig, train_refiner  # noqa: E402

# What the training loop hands its step: the layout of the first batch of the current run, and
# the parameters the run started from (both recorded by wrappers around the loop's own calls).
_record: dict = {}


def _layout(batch) -> list[dict]:
    """Per leaf: the global shape and, per addressable shard, its device and the rows it holds."""
    out = []
    for path, x in jax.tree_util.tree_flatten_with_path(batch)[0]:
        shards = []
        for s in x.addressable_shards:
            rows = list(s.index[0].indices(x.shape[0])[:2]) if x.ndim else None
            shards.append({"device": s.device.id, "rows": rows, "shape": list(s.data.shape)})
        out.append({"leaf": jax.tree_util.keystr(path), "shape": list(x.shape), "shards": shards})
    return out


def _recording_shard_batch(batch, mesh, _shard_batch=_loop.shard_batch):
    out = _shard_batch(batch, mesh)
    if "batch_layout" not in _record:
        _record["batch_layout"] = _layout(out)
    return out


def _recording_fit(loss_fn, init_params, *a, _fit=_loop.fit, **k):
    _record["init_params"] = [np.asarray(x).ravel().tolist() for x in jax.tree.leaves(init_params)]
    return _fit(loss_fn, init_params, *a, **k)


_loop.shard_batch = _recording_shard_batch
flow_training.fit = refiner_training.fit = _recording_fit

TINY_FLOW = CoarseFlowConfig(
    feature_dim=16,
    encoder_channels=(8, 16),
    context_channels=(8, 16),
    hidden_dim=16,
    context_dim=16,
    motion_dim=16,
    head_dim=16,
    iterations=2,
    dw_kernel=3,
)


def zero_flow(a, b):
    return np.zeros((a.shape[0] // 4, a.shape[1] // 4, 2), np.float32)


def summary(res, workdir: Path) -> dict:
    leaves = jax.tree.leaves(res.state.params)
    out = {
        "metrics": [{k: v for k, v in m.items() if k != "step"} for m in read_metrics(workdir)],
        "params": [np.asarray(x).ravel().tolist() for x in leaves],
        "param_devices": sorted({len(x.sharding.device_set) for x in leaves}),
        "num_compiles": res.num_compiles,
        **_record,
    }
    _record.clear()
    return out


def main(root: Path) -> None:
    data = root / "data"
    dg.write_dataset(data, dg.preset("debug", sequences=2, frames=8), "debug")
    steps = 3
    # Adam's eps above the float noise of the gradients: with the default 1e-8, a parameter whose
    # true gradient is ~0 (pure reduction-order noise, ~1e-8) gets a full-size update of random
    # size and sign, and the 1- and 4-device parameters differ by O(lr) there for no fault of
    # the data-parallel step (seen on one CI host: 5.5e-5 vs 1.7e-5).  Real gradients (>> 1e-4)
    # still move their parameters by ~lr per step.
    optim = OptimConfig(total_steps=steps, lr=1e-3, warmup_steps=0, eps=1e-4)
    out = {"device_count": jax.device_count()}
    for n in (1, jax.device_count()):
        loop = LoopConfig(num_devices=n, progress=False, checkpoint_every=steps)
        flow = FlowTrainConfig(
            data=data,
            workdir=root / f"flow_{n}",
            model=TINY_FLOW,
            batch_size=4,
            augment=dataclasses.replace(FlowTrainConfig().augment, crop_size=(64, 96)),
            optim=optim,
            loop=loop,
        )
        out[f"flow_{n}"] = summary(train_flow(flow), flow.workdir)
        ref = RefinerTrainConfig(
            data=data,
            workdir=root / f"refiner_{n}",
            seq_len=8,
            tracks_per_sequence=8,
            sequences_per_step=4,
            min_parallax_deg=0.3,
            median_sequences=0,  # the median-scale pass is not what is compared
            optim=optim,
            loop=loop,
        )
        out[f"refiner_{n}"] = summary(train_refiner(ref, flow_fn=zero_flow, flow_id="zero"), ref.workdir)
    print("RESULT " + json.dumps(out))


if __name__ == "__main__":
    main(Path(sys.argv[1]))
