"""Stage 2 with the shipped readout in the loop: the LK after FlowDec, its W variants, and the
training that goes through them (``RefinerConfig.lk_*``, ``conf_lk``; ``RefinerTrainConfig.coarse_lk``,
``lambda_start``)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
import skimage.data

import data_gen as dg
from kltnet_jax.io import save_params
from kltnet_jax.models import RefinerConfig, init_refiner
from kltnet_jax.ops import extract_patches
from kltnet_jax.train import LoopConfig, OptimConfig
from kltnet_jax.train._init import initial_params
from kltnet_jax.train.refiner import RefinerTrainConfig, SequenceSource, make_loss_fn

pytestmark = pytest.mark.xdist_group("refiner_train")

LK = {"lk_iterations": 5, "lk_template": "joint"}
R = 31


def zero_flow(a, b):
    return np.zeros((a.shape[0] // 4, a.shape[1] // 4, 2), np.float32)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("lkloop")
    dg.write_dataset(root, dg.preset("debug", sequences=2, frames=8), "debug")
    return root


def _cfg(dataset, workdir, refiner: RefinerConfig, **kw):
    base = RefinerTrainConfig(
        data=dataset,
        workdir=workdir,
        refiner=refiner,
        seq_len=8,
        tracks_per_sequence=16,
        sequences_per_step=2,
        min_parallax_deg=0.3,
        median_sequences=2,
        optim=OptimConfig(total_steps=2, warmup_steps=1),
        loop=LoopConfig(checkpoint_every=1, progress=False),
    )
    return dataclasses.replace(base, **kw)


def _photo_tracks(rng, n=6):
    """X0, X_{j-1}, X_j of ``n`` textured tracks on a photograph, X_j shifted by up to 2 px."""
    img = jnp.asarray(skimage.data.camera().astype(np.float32) / 255.0)
    pts = rng.uniform(80, 430, (n, 2))
    shift = rng.uniform(-2, 2, (n, 2))
    cut = lambda p: extract_patches(img, jnp.asarray(p, jnp.float32), R)[0]  # noqa: E731
    f = jnp.asarray(rng.normal(0, 1, (n, 2)), jnp.float32)
    return cut(pts), cut(pts + 0.3 * shift), cut(pts + shift), f, f


def _with_random_confdec(params, rng):
    p = jax.tree.map(np.asarray, params)
    k = p["params"]["ConfDec_out"]["kernel"]
    p["params"]["ConfDec_out"]["kernel"] = rng.normal(0, 0.3, k.shape).astype(np.float32)
    return jax.tree.map(jnp.asarray, p)


def test_corrected_hessian_starts_at_the_hessian_w_and_learns_a_correction(rng):
    """ConfDec's zero-initialised head gives C = I: the corrected W is the Hessian W to rounding;
    a non-zero head changes it, and it stays symmetric positive definite with scale = tr W."""
    args = _photo_tracks(rng)
    cfg = RefinerConfig(**LK, lk_weights="corrected_hessian", lk_weight_gain=0.6)
    model, params = init_refiner(jax.random.key(0), cfg)
    hess = type(model)(dataclasses.replace(cfg, lk_weights="hessian"))
    a, b = model.apply(params, *args), hess.apply(params, *args)
    np.testing.assert_allclose(np.asarray(a.W), np.asarray(b.W), rtol=1e-5, atol=1e-6)
    moved = model.apply(_with_random_confdec(params, rng), *args)
    W = np.asarray(moved.W)
    assert np.max(np.abs(W - np.asarray(b.W)) / np.abs(np.asarray(b.W)).max()) > 1e-2
    np.testing.assert_allclose(W, np.swapaxes(W, -1, -2), atol=1e-6)
    assert np.all(np.linalg.eigvalsh(W) > 0)
    np.testing.assert_allclose(np.asarray(moved.scale), np.trace(W, axis1=-2, axis2=-1), rtol=1e-6)


def test_conf_lk_starts_from_the_unconditioned_refiner(rng, tmp_path):
    """An export trained without ``conf_lk`` loads into a ``conf_lk`` refiner only where the new
    head may be added, and then gives exactly its outputs; the new head then moves W."""
    args = _photo_tracks(rng)
    plain_model, plain = init_refiner(jax.random.key(0), RefinerConfig(**LK))
    plain = _with_random_confdec(plain, rng)
    save_params(tmp_path / "plain.msgpack", plain)
    model, init = init_refiner(jax.random.key(1), RefinerConfig(**LK, conf_lk=True))
    with pytest.raises(ValueError, match="ConfDec_lk.*missing from the export"):
        initial_params(init, tmp_path / "plain.msgpack")
    params, sha = initial_params(init, tmp_path / "plain.msgpack", ("ConfDec_lk",))
    assert len(sha) == 64
    a, b = model.apply(params, *args), plain_model.apply(plain, *args)
    for u, v in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(u), np.asarray(v))
    p = jax.tree.map(np.asarray, params)
    k = p["params"]["ConfDec_lk"]["kernel"]
    p["params"]["ConfDec_lk"]["kernel"] = rng.normal(0, 0.3, k.shape).astype(np.float32)
    c = model.apply(jax.tree.map(jnp.asarray, p), *args)
    assert float(jnp.max(jnp.abs(c.W - a.W))) > 1e-3
    np.testing.assert_array_equal(np.asarray(c.offset), np.asarray(a.offset))  # W only


def test_variants_that_need_the_lk_are_refused_without_it(rng):
    args = _photo_tracks(rng, 2)
    for cfg, match in (
        (RefinerConfig(conf_lk=True), "conf_lk needs the LK"),
        (RefinerConfig(lk_weights="corrected_hessian"), "needs the LK readout"),
        (RefinerConfig(**LK, lk_weights="corrected_hessian", weights="isotropic"), "needs weights='anisotropic'"),
    ):
        with pytest.raises(ValueError, match=match):
            init_refiner(jax.random.key(0), cfg)[0].init(jax.random.key(0), *args)


@pytest.mark.parametrize("adjoint", ["unrolled", "implicit"])
def test_gradients_reach_every_head_through_the_readout(dataset, tmp_path, adjoint):
    """With the LK (and its half-resolution level) in the loop, the loss reaches FlowDec, ConfDec
    and ConfDec_lk, with finite gradients everywhere (tracks near the border included: the debug
    scenes' tracks reach the edge)."""
    refiner = RefinerConfig(**LK, lk_adjoint=adjoint, lk_weights="corrected_hessian", lk_weight_gain=0.6, conf_lk=True)
    cfg = _cfg(dataset, tmp_path, refiner, coarse_lk=True)
    src = SequenceSource(cfg, zero_flow, "zero")
    model, params = init_refiner(jax.random.key(0), cfg.model_config)
    params = jax.tree.map(lambda p: p + 0.01 * jnp.ones_like(p), params)
    batch = jax.tree.map(jnp.asarray, src.batch(0))
    loss_fn = make_loss_fn(model, cfg)
    (loss, aux), g = jax.jit(jax.value_and_grad(lambda p: loss_fn(p, batch, None), has_aux=True))(params)
    assert np.isfinite(float(loss)) and "l_start" in aux
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(g))
    g = g["params"]
    for head in ("FlowDec_out", "ConfDec_out", "ConfDec_lk"):
        assert float(jnp.abs(g[head]["kernel"]).max()) > 0, head


def test_a_short_run_with_the_lk_in_the_loop_lowers_its_loss(dataset, tmp_path):
    """Twenty Adam steps on one fixed batch from a random start: the loss through the readout
    (offset after the LK, FlowDec's start, triangulation with the corrected Hessian W) falls."""
    refiner = RefinerConfig(**LK, lk_weights="corrected_hessian", lk_weight_gain=0.6, conf_lk=True)
    cfg = _cfg(dataset, tmp_path, refiner, coarse_lk=True)
    src = SequenceSource(cfg, zero_flow, "zero")
    model, params = init_refiner(jax.random.key(0), cfg.model_config)
    batch = jax.tree.map(jnp.asarray, src.batch(0))
    loss_fn = make_loss_fn(model, cfg)
    opt = optax.adam(3e-3)

    @jax.jit
    def step(p, s):
        (loss, aux), g = jax.value_and_grad(lambda q: loss_fn(q, batch, None), has_aux=True)(p)
        u, s = opt.update(g, s, p)
        return optax.apply_updates(p, u), s, loss, aux

    state = opt.init(params)
    history = []
    for _ in range(20):
        params, state, loss, aux = step(params, state)
        history.append((float(loss), float(aux["l_start"]), float(aux["l_tri"])))
    first, last = history[0], history[-1]
    assert np.all(np.isfinite(np.asarray(history)))
    assert last[0] < 0.8 * first[0], history
    assert last[1] < first[1], history  # FlowDec's own offset improves, not only the readout's
