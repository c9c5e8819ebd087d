"""bfloat16 compute (``compute_dtype``): the models really compute in bf16, the parameters and
their gradients stay float32, and both stages still learn a fixed batch."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import data_gen as dg
from kltnet_jax.models import CoarseFlowConfig, init_coarse_flow, init_refiner
from kltnet_jax.train._precision import cast_floating, mixed_apply
from kltnet_jax.train.flow import FlowTrainConfig, PairSource
from kltnet_jax.train.flow import make_loss_fn as flow_loss_fn
from kltnet_jax.train.refiner import RefinerTrainConfig, SequenceSource
from kltnet_jax.train.refiner import make_loss_fn as refiner_loss_fn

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


# Long enough for both losses to fall well below the convergence bounds below (measured: the
# refiner from 171 to ~1.5 by step 12, the tiny flow net from 4.8 to ~1.0 by step 14; with no
# learning they stay at their start), short enough to keep the suite fast.
STEPS = 15


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("bf16data")
    dg.write_dataset(root, dg.preset("debug", sequences=2, frames=8), "debug")
    return root


def test_cast_floating_leaves_ints_bools_and_keys():
    tree = {"f": jnp.ones(2), "i": jnp.arange(2), "b": jnp.ones(2, bool), "k": jax.random.key(0)}
    out = cast_floating(tree, jnp.bfloat16)
    assert out["f"].dtype == jnp.bfloat16
    assert out["i"].dtype == tree["i"].dtype and out["b"].dtype == jnp.bool_
    assert jax.dtypes.issubdtype(out["k"].dtype, jax.dtypes.prng_key)
    with pytest.raises(ValueError, match="compute_dtype"):
        mixed_apply(lambda p: p, "float16")


def _overfit(loss_fn, params, batch, steps, lr):
    opt = optax.adam(lr)
    state = opt.init(params)
    key = jax.random.key(0)

    @jax.jit
    def step(p, s):
        (loss, _), g = jax.value_and_grad(loss_fn, has_aux=True)(p, batch, key)
        upd, s = opt.update(g, s, p)
        return optax.apply_updates(p, upd), s, loss, g

    losses = []
    for _ in range(steps):
        params, state, loss, grads = step(params, state)
        losses.append(float(loss))
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(params))
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(grads))
    return np.asarray(losses), step


def _has_bf16_compute(step, *args) -> bool:
    # Convolutions, not any bf16 op: CoarseFlowNet's correlation matmul is bf16 in float32 mode too.
    text = step.lower(*args).as_text()
    return any("convolution" in line and "bf16" in line for line in text.splitlines())


def test_refiner_trains_in_bfloat16(dataset, tmp_path):
    def zero_flow(a, b):
        return np.zeros((a.shape[0] // 4, a.shape[1] // 4, 2), np.float32)

    results = {}
    for dtype in ("float32", "bfloat16"):
        cfg = RefinerTrainConfig(
            data=dataset,
            workdir=tmp_path / dtype,
            seq_len=8,
            tracks_per_sequence=16,
            sequences_per_step=2,
            min_parallax_deg=0.3,
            compute_dtype=dtype,
        )
        src = SequenceSource(cfg, zero_flow, "zero")
        batch = jax.tree.map(jnp.asarray, src.batch(0))
        model, params = init_refiner(jax.random.key(0), cfg.model_config)
        losses, step = _overfit(refiner_loss_fn(model, cfg), params, batch, STEPS, 3e-3)
        results[dtype] = losses
        assert _has_bf16_compute(step, params, optax.adam(1e-3).init(params)) == (dtype == "bfloat16")
    for dtype, losses in results.items():
        assert np.all(np.isfinite(losses)), dtype
        assert losses[-5:].mean() < 0.6 * losses[:3].mean(), (dtype, losses[:3], losses[-5:])
    # bf16 computes the same training steps: the two loss curves agree while rounding has not yet
    # compounded.  This overfit is chaotic from the fourth step on (the first update takes the loss
    # from 171 to 7): there even float32 changes by 25-35% between XLA optimisation levels (step 3:
    # 2.2 at the default level, 1.6 at level 0), and after 40 steps bf16 ended at 1.1x the float32
    # loss on one machine and 2.2x on another.  The first three losses agree within 1% at both
    # levels (measured), so bf16 must match float32 there within 5%; both must still converge (above).
    np.testing.assert_allclose(results["bfloat16"][:3], results["float32"][:3], rtol=0.05)


def test_flow_trains_in_bfloat16(dataset):
    results = {}
    for dtype in ("float32", "bfloat16"):
        cfg = FlowTrainConfig(
            data=dataset,
            model=TINY_FLOW,
            batch_size=2,
            compute_dtype=dtype,
            augment=dataclasses.replace(FlowTrainConfig().augment, crop_size=(64, 96)),
        )
        batch = jax.tree.map(jnp.asarray, PairSource(cfg).batch(0))
        model, params = init_coarse_flow(jax.random.key(0), TINY_FLOW, (64, 96))
        losses, step = _overfit(flow_loss_fn(model, cfg), params, batch, STEPS, 3e-3)
        results[dtype] = losses
        assert _has_bf16_compute(step, params, optax.adam(1e-3).init(params)) == (dtype == "bfloat16")
    for dtype, losses in results.items():
        assert np.all(np.isfinite(losses)), dtype
        assert losses[-5:].mean() < 0.7 * losses[:3].mean(), (dtype, losses[:3], losses[-5:])
    # bf16 computes the same training steps: the two loss curves agree while rounding has not yet
    # compounded (measured within 6% over the first five steps on an AMD EPYC host).  Later the
    # curves decorrelate (Adam overfitting one batch is chaotic): after 40 steps bf16 ended at 1.1x
    # the float32 loss on one machine and 2.2x (0.46 vs 0.21, from 171) on another, so their end
    # values are no test of the compute path; both must still converge (above).
    np.testing.assert_allclose(results["bfloat16"][:5], results["float32"][:5], rtol=0.1)


def test_flow_fine_tuning_starts_from_the_given_export(dataset, tmp_path):
    """``FlowTrainConfig.init_weights``: a learning-rate-0 run exports the weights it started from."""
    from kltnet_jax.io import load_exported_params, read_params_metadata, save_params
    from kltnet_jax.train import LoopConfig, OptimConfig
    from kltnet_jax.train.flow import train_flow

    _, params = init_coarse_flow(jax.random.key(7), TINY_FLOW, (64, 96))
    start = tmp_path / "start.msgpack"
    save_params(start, params, {"kind": "coarse_flow"})
    cfg = FlowTrainConfig(
        data=dataset,
        workdir=tmp_path / "ft",
        model=TINY_FLOW,
        batch_size=2,
        init_weights=start,
        augment=dataclasses.replace(FlowTrainConfig().augment, crop_size=(64, 96)),
        optim=OptimConfig(total_steps=1, warmup_steps=0, lr=0.0),
        loop=LoopConfig(checkpoint_every=1, progress=False),
    )
    train_flow(cfg)
    out = load_exported_params(tmp_path / "ft" / "coarse_flow.msgpack")
    for x, y in zip(jax.tree.leaves(load_exported_params(start)), jax.tree.leaves(out)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert read_params_metadata(tmp_path / "ft" / "coarse_flow.msgpack")["init_weights"] == str(start)
