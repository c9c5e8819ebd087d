"""CoarseFlowNet: shapes/strides, the encode/context/decode split, convex upsampling, sparse flow
coordinates, and a tiny model overfitting one pair (learning is real)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from kltnet_jax.losses import epe, mol_loss
from kltnet_jax.models import (
    CoarseFlowConfig,
    CoarseFlowNet,
    convex_upsample,
    count_params,
    init_coarse_flow,
    sparse_flow,
)

TINY = CoarseFlowConfig(
    feature_dim=32,
    encoder_channels=(16, 32),
    context_channels=(16, 32),
    hidden_dim=32,
    context_dim=32,
    motion_dim=32,
    head_dim=32,
    iterations=2,
    dw_kernel=3,  # 9 taps instead of 49: keeps XLA compile time of the unrolled update small
)


@pytest.mark.parametrize("shape,rgb", [((32, 48), False), ((64, 96), True), ((80, 64), False)])
def test_shapes_and_strides(key, shape, rgb):
    """Traced with eval_shape (no XLA compile); the numeric paths are run in the tests below."""
    H, W = shape
    cfg = CoarseFlowConfig(iterations=3)
    model = CoarseFlowNet(cfg)
    params = jax.eval_shape(model.init, key, jnp.zeros((1, 32, 32)), jnp.zeros((1, 32, 32)))
    img = jax.ShapeDtypeStruct((2, H, W, 3) if rgb else (2, H, W), jnp.float32)
    out = jax.eval_shape(model.apply, params, img, img)
    assert out.flows.shape == (3, 2, H // 4, W // 4, 2)
    assert out.mol.shape == (3, 2, H // 4, W // 4, cfg.mol_channels)
    assert out.flow_coarse.shape == (2, H // 16, W // 16, 2)
    feat = jax.eval_shape(lambda p, x: model.apply(p, x, method=CoarseFlowNet.encode), params, img)
    hid, ctx = jax.eval_shape(lambda p, x: model.apply(p, x, method=CoarseFlowNet.context), params, img)
    assert feat.shape == (2, H // 16, W // 16, cfg.feature_dim)
    assert hid.shape == (2, H // 16, W // 16, cfg.hidden_dim)
    assert ctx.shape == (2, H // 16, W // 16, cfg.context_dim)


def test_vga_shapes_abstract(key):
    """640x480 (the benchmark size) traces to the documented shapes (no compute: eval_shape)."""
    model = CoarseFlowNet()
    img = jax.ShapeDtypeStruct((1, 480, 640), jnp.float32)
    params = jax.eval_shape(model.init, key, img, img)
    out = jax.eval_shape(model.apply, params, img, img)
    assert out.flows.shape == (4, 1, 120, 160, 2)
    assert out.flow_coarse.shape == (1, 30, 40, 2)
    n = count_params(params)
    assert 1e5 < n < 1.5e6, n


def test_rejects_bad_size(key):
    model = CoarseFlowNet()
    img = jnp.zeros((1, 40, 64), jnp.float32)
    with pytest.raises(ValueError, match="multiples of 16"):
        model.init(key, img, img)


def test_split_equals_call_and_last_equals_all(key, rng):
    model, params = init_coarse_flow(key, TINY, image_shape=(48, 64))
    a = jnp.asarray(rng.uniform(size=(1, 48, 64)), jnp.float32)
    b = jnp.asarray(rng.uniform(size=(1, 48, 64)), jnp.float32)
    full = jax.jit(model.apply)(params, a, b)
    encode = jax.jit(lambda p, x: model.apply(p, x, method=CoarseFlowNet.encode))
    context = jax.jit(lambda p, x: model.apply(p, x, method=CoarseFlowNet.context))
    decode = jax.jit(
        lambda p, f1, f2, h, c, up: model.apply(p, f1, f2, h, c, upsample=up, method=CoarseFlowNet.decode),
        static_argnums=5,
    )
    f1, f2 = encode(params, a), encode(params, b)
    h, c = context(params, a)
    split = decode(params, f1, f2, h, c, "all")
    np.testing.assert_allclose(np.asarray(split.flows), np.asarray(full.flows), rtol=1e-5, atol=1e-6)
    assert np.abs(np.asarray(full.flows)).max() > 0  # non-trivial output
    last = decode(params, f1, f2, h, c, "last")
    assert last.flows.shape[0] == 1
    np.testing.assert_allclose(np.asarray(last.flows[0]), np.asarray(full.flows[-1]), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(last.mol[0]), np.asarray(full.mol[-1]), rtol=1e-5, atol=1e-6)


def test_convex_upsample_constant(rng):
    """Any softmax mask is a convex combination, so a constant field stays constant (also at the
    border: neighbours are edge-replicated); the model multiplies flow by the factor outside."""
    B, h, w, f = 2, 3, 5, 4
    const = jnp.asarray([1.5, -2.25, 0.3], jnp.float32)
    x = jnp.broadcast_to(const, (B, h, w, 3))
    mask = jnp.asarray(rng.normal(scale=3, size=(B, h, w, 9 * f * f)), jnp.float32)
    up = convex_upsample(x, mask, f)
    assert up.shape == (B, h * f, w * f, 3)
    np.testing.assert_allclose(np.asarray(up), np.broadcast_to(np.asarray(const), up.shape), rtol=1e-6)
    scaled = convex_upsample(f * x, mask, f)
    np.testing.assert_allclose(np.asarray(scaled), f * np.broadcast_to(np.asarray(const), up.shape), rtol=1e-6)


def test_convex_upsample_uniform_mask_is_local_average():
    """A zero mask gives equal weights 1/9: every sub-pixel of a cell is its 3x3 neighbourhood mean."""
    x = jnp.arange(12, dtype=jnp.float32).reshape(1, 3, 4, 1)
    up = convex_upsample(x, jnp.zeros((1, 3, 4, 9 * 4)), 2)
    xp = np.pad(np.asarray(x)[0, :, :, 0], 1, mode="edge")
    mean = np.mean([xp[i : i + 3, j : j + 4] for i in range(3) for j in range(3)], axis=0)
    np.testing.assert_allclose(np.asarray(up)[0, ::2, ::2, 0], mean, rtol=1e-6)


def test_sparse_flow_coordinates():
    """flow_q(x_q, y_q) = (x_q, 2 y_q) in 1/4 px; at full-res x the 1/4 grid position is
    (x + 0.5)/4 - 0.5, so the full-res flow is 4 * that = (x - 1.5, 2 (y - 1.5))."""
    h, w = 6, 8
    ys, xs = np.meshgrid(np.arange(h, dtype=np.float32), np.arange(w, dtype=np.float32), indexing="ij")
    fq = jnp.asarray(np.stack([xs, 2 * ys], -1))
    pts = jnp.asarray([[2.0, 2.0], [10.3, 7.9], [17.0, 13.5], [29.5, 21.5]], jnp.float32)
    got = sparse_flow(fq, pts)
    want = np.stack([pts[:, 0] - 1.5, 2 * (pts[:, 1] - 1.5)], -1)
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-6, atol=1e-5)
    # A constant 1/4-res flow c becomes 4c in full-res pixels everywhere, border included.
    const = sparse_flow(jnp.full((h, w, 2), 0.75, jnp.float32), jnp.asarray([[0.0, 0.0], [31.0, 23.0]]))
    np.testing.assert_allclose(np.asarray(const), 3.0, rtol=1e-6)


def _texture(rng, H, W):
    """Smooth random texture in [0, 1] (box-blurred noise), so small shifts are well defined."""
    x = rng.uniform(size=(H + 8, W + 8))
    for _ in range(2):
        x = sum(np.roll(np.roll(x, i, 0), j, 1) for i in (-1, 0, 1) for j in (-1, 0, 1)) / 9
    x = x[4:-4, 4:-4]
    return ((x - x.min()) / (x.max() - x.min())).astype(np.float32)


def test_tiny_model_overfits_one_pair(key, rng):
    """Fixed 64x64 pair translated by (8, -4) full-res px = (2, -1) px at 1/4 resolution.

    Adam on the full sequence loss; checked on the final iteration (what the tracker uses): its
    MoL loss drops by more than 5x and its EPE by more than 10x, and the whole sequence loss by more
    than 3x.  (The first of the two iterations plateaus near half the motion within this budget, as
    the stopped gradient leaves it only its own, gamma-discounted loss term; the sum is therefore
    not asked for 5x.)
    """
    H = W = 64
    big = _texture(rng, H + 16, W + 16)
    a = big[8 : 8 + H, 8 : 8 + W]
    b = big[12 : 12 + H, 0:W]  # b(x, y) = a(x - 8, y + 4): content moves by (+8, -4)
    img1, img2 = jnp.asarray(a)[None], jnp.asarray(b)[None]
    gt = jnp.broadcast_to(jnp.asarray([2.0, -1.0], jnp.float32), (1, H // 4, W // 4, 2))
    model, params = init_coarse_flow(key, TINY, image_shape=(H, W))
    steps = 250
    opt = optax.adam(optax.warmup_cosine_decay_schedule(0.0, 1e-2, 20, steps, 5e-4))
    state = opt.init(params)

    def loss_fn(p):
        out = model.apply(p, img1, img2)
        final = mol_loss(out.flows[-1:], out.mol[-1:], gt)
        return mol_loss(out.flows, out.mol, gt), (final, epe(out.flows[-1], gt))

    @jax.jit
    def step(p, s):
        (loss, aux), g = jax.value_and_grad(loss_fn, has_aux=True)(p)
        upd, s = opt.update(g, s, p)
        return optax.apply_updates(p, upd), s, loss, aux

    hist = []
    for _ in range(steps):
        params, state, loss, (final, e) = step(params, state)
        hist.append((float(loss), float(final), float(e)))
    hist = np.asarray(hist)
    assert np.all(np.isfinite(hist))
    first, last = hist[:3].mean(0), hist[-10:].mean(0)
    assert first[1] / last[1] > 5, (first, last)  # final-iteration MoL loss
    assert first[2] / last[2] > 10 and last[2] < 0.2, (first, last)  # final-iteration EPE (1/4 px)
    assert first[0] / last[0] > 3, (first, last)  # whole sequence loss


def test_soft_argmax_reads_window_offsets_in_level0_pixels():
    """A sharp peak at (dx, dy) in level l's window reads as (dx, dy) * 2**l (level-0 feature px),
    with window channel l * (2r+1)^2 + (dy + r) * (2r+1) + (dx + r) as ``lookup_pyramid`` lays it out."""
    import flax.linen as nn

    from kltnet_jax.models._coarse_flow import _soft_argmax

    cfg = CoarseFlowConfig()
    r, k = cfg.radius, 2 * cfg.radius + 1

    class M(nn.Module):
        @nn.compact
        def __call__(self, c):
            return _soft_argmax(self, c, cfg)

    c = np.full((1, 2, 3, cfg.levels * k * k), -5.0, np.float32)
    c[0, 1, 2, (0 + r) * k + (2 + r)] = 40.0  # level 0: dx=+2, dy=0
    c[0, 1, 2, k * k + (-3 + r) * k + (1 + r)] = 40.0  # level 1: dx=+1, dy=-3
    m = M()
    out = np.asarray(m.apply(m.init(jax.random.key(0), c), c))
    np.testing.assert_allclose(out[0, 1, 2], [2.0, 0.0, 2.0, -6.0], atol=1e-5)
    np.testing.assert_allclose(out[0, 0, 0], 0.0, atol=1e-5)  # flat window: no preferred offset


def test_soft_argmax_equals_softmax_expectation_values_and_gradients(rng):
    """The fused form (one matmul against [offsets, 1]) is softmax(t * corr) @ offsets per level:
    values and gradients (corr and the learned temperature) to float32 rounding."""
    import flax.linen as nn

    from kltnet_jax.models._coarse_flow import _soft_argmax

    cfg = CoarseFlowConfig()
    r, k = cfg.radius, 2 * cfg.radius + 1
    d = np.arange(-r, r + 1, dtype=np.float32)
    off = np.stack(np.meshgrid(d, d, indexing="xy"), -1).reshape(k * k, 2)

    class M(nn.Module):
        @nn.compact
        def __call__(self, c):
            return _soft_argmax(self, c, cfg)

    def reference(params, c):
        t = jnp.exp(params["params"]["sa_log_temp"])
        z = c.reshape(c.shape[:-1] + (cfg.levels, k * k)) * t.reshape(1, 1, 1, cfg.levels, 1)
        p = jax.nn.softmax(z, axis=-1)
        return jnp.concatenate([p[..., lvl, :] @ (off * 2.0**lvl) for lvl in range(cfg.levels)], -1)

    c = jnp.asarray(rng.normal(0, 4, (2, 5, 6, cfg.levels * k * k)).astype(np.float32))
    m = M()
    params = m.init(jax.random.key(0), c)
    params = jax.tree.map(lambda a: a + 0.3, params)  # a temperature other than 1
    w = jnp.asarray(rng.normal(size=(2, 5, 6, 2 * cfg.levels)).astype(np.float32))
    np.testing.assert_allclose(np.asarray(m.apply(params, c)), np.asarray(reference(params, c)), atol=2e-6, rtol=1e-5)
    ga = jax.grad(lambda p, c: jnp.sum(w * m.apply(p, c)), (0, 1))(params, c)
    gb = jax.grad(lambda p, c: jnp.sum(w * reference(p, c)), (0, 1))(params, c)
    for a, b in zip(jax.tree.leaves(ga), jax.tree.leaves(gb)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-5, rtol=1e-4)
