"""TriPatchRefiner: output contract per variant, the variants' defining invariances, finite
gradients, and a short training run that must actually learn sub-pixel offsets."""

from __future__ import annotations

import dataclasses
import functools

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from kltnet_jax.geometry import weight_scale
from kltnet_jax.models import RefinerConfig, RefinerOutput, init_refiner
from kltnet_jax.models._refiner import cost_volume
from kltnet_jax.ops import extract_patches

R = 31


@functools.cache
def _model(patches: str, weights: str):
    """Initialised once per variant for the whole module (init and compile dominate the runtime)."""
    cfg = RefinerConfig(patches=patches, weights=weights)
    model, params = init_refiner(jax.random.key(0), cfg)
    # The heads start at zero (offset 0, W = I/2 for every input); randomise them so the
    # tests below see input-dependent outputs.
    rng = np.random.default_rng(1)
    p = jax.tree.map(np.asarray, params)
    for head in ("FlowDec_out", "ConfDec_out"):
        k = p["params"][head]["kernel"]
        p["params"][head]["kernel"] = rng.normal(0, 0.3, k.shape).astype(np.float32)
    return model, jax.tree.map(jnp.asarray, p), jax.jit(model.apply)


def _inputs(rng, batch=(5,)):
    x = [jnp.asarray(rng.random(batch + (R, R)).astype(np.float32)) for _ in range(3)]
    f = [jnp.asarray(rng.normal(0, 3, batch + (2,)).astype(np.float32)) for _ in range(2)]
    return (*x, *f)


def test_cost_volume_matches_direct_loop(rng):
    """vol[b, u, d] = <f_ref[b, u], f_tgt[b, u + d]> / sqrt(C), zero where u + d leaves the grid;
    displacements are ordered row-major over (dy, dx) in {-r..r}^2."""
    B, n, C, r = 2, 5, 3, 2
    a = rng.normal(size=(B, n, n, C)).astype(np.float32)
    b = rng.normal(size=(B, n, n, C)).astype(np.float32)
    expected = np.zeros((B, n, n, (2 * r + 1) ** 2), np.float32)
    for i in range(n):
        for j in range(n):
            for k, (di, dj) in enumerate((di, dj) for di in range(-r, r + 1) for dj in range(-r, r + 1)):
                if 0 <= i + di < n and 0 <= j + dj < n:
                    expected[:, i, j, k] = np.sum(a[:, i, j] * b[:, i + di, j + dj], -1) / np.sqrt(C)
    got = jax.jit(cost_volume, static_argnums=2)(jnp.asarray(a), jnp.asarray(b), r)
    np.testing.assert_allclose(np.asarray(got), expected, rtol=1e-5, atol=1e-5)


VARIANTS = [("triplet", "anisotropic"), ("two", "anisotropic"), ("triplet", "isotropic"), ("triplet", "none")]


@pytest.mark.parametrize("patches,weights", VARIANTS)
def test_shapes(rng, patches, weights):
    model, params, apply = _model(patches, weights)
    out = apply(params, *_inputs(rng))
    assert isinstance(out, RefinerOutput)
    assert out.offset.shape == (5, 2) and out.raw.shape == (5, 3)
    assert out.W.shape == (5, 2, 2) and out.scale.shape == (5,)
    assert all(a.dtype == jnp.float32 for a in jax.tree.leaves(out))
    assert all(np.all(np.isfinite(np.asarray(a))) for a in jax.tree.leaves(out))


def test_per_example_call_matches_batched(rng):
    """One track without a batch axis gives the same numbers as its row of a batched call."""
    _, params, apply = _model("triplet", "anisotropic")
    args = _inputs(rng)
    out = apply(params, *args)
    one = apply(params, *(a[2] for a in args))
    assert one.offset.shape == (2,) and one.W.shape == (2, 2) and one.scale.shape == ()
    for a, b in zip(jax.tree.leaves(one), jax.tree.leaves(out)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b[2]), rtol=1e-5, atol=1e-5)


def test_untrained_refiner_is_neutral(rng):
    """Zero-initialised heads: offset 0 and W = s R diag(1/2, 1/2) R^T = I/2 with s = 1."""
    model, params = init_refiner(jax.random.key(3))
    out = jax.jit(model.apply)(params, *_inputs(rng))
    np.testing.assert_array_equal(np.asarray(out.offset), 0.0)
    np.testing.assert_allclose(np.asarray(out.W), np.broadcast_to(0.5 * np.eye(2), (5, 2, 2)), atol=1e-6)
    np.testing.assert_allclose(np.asarray(out.scale), 1.0)


def test_anisotropic_W_is_symmetric_positive_definite(rng):
    """Eigenvalues of s R diag(beta, 1-beta) R^T are s*beta and s*(1-beta): positive, summing to s."""
    _, params, apply = _model("triplet", "anisotropic")
    out = apply(params, *_inputs(rng, (64,)))
    W = np.asarray(out.W, np.float64)
    np.testing.assert_allclose(W, np.swapaxes(W, -1, -2), atol=1e-6)
    eig = np.linalg.eigvalsh(W)
    assert np.all(eig > 0)
    np.testing.assert_allclose(eig.sum(-1), np.asarray(out.scale), rtol=1e-5)
    # The randomised head must make W genuinely anisotropic and input dependent.
    assert np.ptp(eig[:, 1] / eig[:, 0]) > 1e-2


def test_two_patch_variant_ignores_x0(rng):
    """The two-patch ablation uses only (X_{j-1}, X_j); the triplet must depend on X0."""
    x0, xp, xc, fc, fp = _inputs(rng)
    other_x0 = jnp.asarray(rng.random(x0.shape).astype(np.float32))
    _, params, apply = _model("two", "anisotropic")
    a, b = apply(params, x0, xp, xc, fc, fp), apply(params, other_x0, xp, xc, fc, fp)
    for u, v in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(u), np.asarray(v))
    _, params, apply = _model("triplet", "anisotropic")
    a, b = apply(params, x0, xp, xc, fc, fp), apply(params, other_x0, xp, xc, fc, fp)
    assert np.max(np.abs(np.asarray(a.offset) - np.asarray(b.offset))) > 1e-4


def test_isotropic_and_none_weights(rng):
    """isotropic: W = s I with s = weight_scale(s~); none: W = I and s = 1."""
    args = _inputs(rng)
    _, params, apply = _model("triplet", "isotropic")
    out = apply(params, *args)
    s = np.asarray(weight_scale(out.raw[:, 0]))
    np.testing.assert_allclose(np.asarray(out.W), s[:, None, None] * np.eye(2), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(out.scale), s, rtol=1e-6)
    assert np.ptp(s) > 1e-3
    _, params, apply = _model("triplet", "none")
    out = apply(params, *args)
    np.testing.assert_array_equal(np.asarray(out.W), np.broadcast_to(np.eye(2), (5, 2, 2)))
    np.testing.assert_array_equal(np.asarray(out.scale), 1.0)


def test_gradients_are_finite(rng):
    """Gradients w.r.t. parameters and patches are finite, including for a flat (textureless)
    patch, where a plain standard deviation would have an infinite slope."""
    model, params, _ = _model("triplet", "anisotropic")
    x0, xp, xc, fc, fp = _inputs(rng)
    xc = xc.at[0].set(0.5)  # flat current patch

    def loss(params, xc):
        out = model.apply(params, x0, xp, xc, fc, fp)
        return jnp.sum(out.offset**2) + jnp.sum(out.W) + jnp.sum(out.raw)

    gp, gx = jax.jit(jax.grad(loss, argnums=(0, 1)))(params, xc)
    leaves = jax.tree.leaves(gp)
    assert all(np.all(np.isfinite(np.asarray(g))) for g in leaves)
    assert np.all(np.isfinite(np.asarray(gx)))
    # Both the shared encoder and the two heads receive signal.
    for name in ("FeatEnc", "FlowDec_out", "ConfDec_out"):
        assert any(np.any(np.asarray(g) != 0) for g in jax.tree.leaves(gp["params"][name])), name


def _texture(rng, size=160, sigma=2.0):
    """Smooth random texture in [0, 1]: blurred white noise (correlation length ~ sigma px)."""
    img = cv2.GaussianBlur(rng.random((size, size)).astype(np.float32), (0, 0), sigma)
    return (img - img.min()) / (img.max() - img.min())


def _synthetic_tracks(rng, image, n, shift=3.0):
    """A static scene: X0 at the true point p, X_{j-1} at p + (|e| <= 0.5 px), X_j at the coarse
    guess p + e with e ~ U(-shift, shift)^2; the correct refinement offset is -e."""
    p = rng.uniform(20, image.shape[0] - 21, (n, 2)).astype(np.float32)
    e = rng.uniform(-shift, shift, (n, 2)).astype(np.float32)
    e_prev = rng.uniform(-0.5, 0.5, (n, 2)).astype(np.float32)
    img = jnp.asarray(image)
    x0, _ = extract_patches(img, jnp.asarray(p))
    xp, _ = extract_patches(img, jnp.asarray(p + e_prev))
    xc, _ = extract_patches(img, jnp.asarray(p + e))
    # Flow priors carry no information here: the offset must come from the patches.
    fc, fp = (jnp.asarray(rng.normal(0, 3, (n, 2)).astype(np.float32)) for _ in range(2))
    return (x0, xp, xc, fc, fp), jnp.asarray(-e)


def test_short_training_learns_subpixel_offsets(rng):
    """Adam on the L1 offset loss (the paper's L_offset) for 250 steps of 32 tracks drawn from two
    textures; on a third, unseen texture the mean offset error must drop from that of the
    coarse guess (~2.2 px for e ~ U(-3, 3)^2) to under a third of it (reached: ~0.45 px)."""
    train = [_synthetic_tracks(rng, _texture(rng), 512) for _ in range(2)]
    X = tuple(jnp.concatenate([t[0][i] for t in train]) for i in range(5))
    Y = jnp.concatenate([t[1] for t in train])
    X_test, Y_test = _synthetic_tracks(rng, _texture(rng), 256)

    model, params = init_refiner(jax.random.key(0))
    opt = optax.adam(3e-3)
    state = opt.init(params)

    def loss(params, idx):
        out = model.apply(params, *(a[idx] for a in X))
        return jnp.mean(jnp.abs(out.offset - Y[idx]))

    @jax.jit
    def step(params, state, idx):
        value, grad = jax.value_and_grad(loss)(params, idx)
        updates, state = opt.update(grad, state, params)
        return optax.apply_updates(params, updates), state, value

    @jax.jit
    def test_error(params):
        return jnp.mean(jnp.linalg.norm(model.apply(params, *X_test).offset - Y_test, axis=-1))

    coarse_error = float(jnp.mean(jnp.linalg.norm(Y_test, axis=-1)))
    assert float(test_error(params)) == pytest.approx(coarse_error)  # zero-initialised offset head
    for idx in rng.integers(0, Y.shape[0], (250, 32)):
        params, state, _ = step(params, state, jnp.asarray(idx))
    final_error = float(test_error(params))
    print(f"offset error on unseen texture: coarse {coarse_error:.3f} px -> refined {final_error:.3f} px")
    assert np.isfinite(final_error)
    assert final_error < coarse_error / 3, (coarse_error, final_error)


def _photo_patches(shift, n=12):
    """Patches of a photograph at GFTT corners (template) and ``shift`` px away (current)."""
    import skimage.data

    img = skimage.data.camera()
    mask = np.zeros(img.shape, np.uint8)
    mask[60:-60, 60:-60] = 255
    pts = cv2.goodFeaturesToTrack(img, n, 0.01, 20, mask=mask).reshape(-1, 2).astype(np.float32)
    g = jnp.asarray(img.astype(np.float32) / 255)
    t, _ = extract_patches(g, jnp.asarray(pts), R)
    x, _ = extract_patches(g, jnp.asarray(pts + np.asarray(shift, np.float32)), R)
    return t, x


@pytest.mark.parametrize("template", ["previous", "reference", "previous+reference", "joint"])
def test_lk_readout_has_an_exact_zero_and_unit_gain(template):
    """A refiner whose random FlowDec head is far from the answer: the paper's readout is off by
    its own error; with the LK readout, aligned patches give offset 0 and a patch cut s px away
    gives -s, whatever FlowDec said (the readout owns no parameters: same params)."""
    model, params, _ = _model("triplet", "anisotropic")
    lk = type(model)(RefinerConfig(lk_iterations=6, lk_template=template))
    t, _ = _photo_patches((0.0, 0.0))
    z = jnp.zeros((len(t), 2), jnp.float32)
    paper = np.asarray(model.apply(params, t, t, t, z, z).offset)
    assert np.median(np.linalg.norm(paper, axis=-1)) > 0.05  # the head really is off
    got = np.linalg.norm(np.asarray(lk.apply(params, t, t, t, z, z).offset), axis=-1)
    assert np.median(got) < 1e-3 and got.max() < 0.02  # starts far off converge more slowly
    s = np.array([0.7, -0.4], np.float32)
    t, x = _photo_patches(s)
    fc = jnp.broadcast_to(jnp.asarray(s), (len(t), 2))
    got = np.asarray(lk.apply(params, t, t, x, fc, z).offset)
    # Bilinear patches of a photograph: the shifted patch is itself interpolated, ~0.02 px bias.
    assert np.median(np.linalg.norm(got + s, axis=-1)) < 0.05


def test_lk_readout_off_is_the_paper_readout(rng):
    """lk_iterations = 0 is the paper's module, output for output."""
    model, params, apply = _model("triplet", "anisotropic")
    other = type(model)(RefinerConfig(lk_iterations=0, lk_template="reference"))
    a = _inputs(rng)
    for u, v in zip(apply(params, *a), jax.jit(other.apply)(params, *a)):
        np.testing.assert_array_equal(np.asarray(u), np.asarray(v))


def test_unknown_lk_template_is_refused():
    model, params, _ = _model("triplet", "anisotropic")
    bad = type(model)(RefinerConfig(lk_iterations=2, lk_template="future"))
    x = jnp.zeros((1, R, R), jnp.float32)
    f = jnp.zeros((1, 2), jnp.float32)
    with pytest.raises(ValueError, match="lk_template"):
        bad.apply(params, x, x, x, f, f)


def test_canonical_conv_gradients_equal_xla_transpose_rules(rng, x64):
    """conv_grad="canonical" (ops.conv2d_valid, the stem's matmul kernel gradient, recomputation
    in the backward pass) vs "xla" (JAX's own derivatives of the original program), same
    parameters: equal values and parameter gradients through the refine_sequence scan, where
    XLA:CPU treats the two differently.  In float64: in float32 this recurrence amplifies
    rounding (a position's floor can flip between two programs), so both float32 gradients
    differ from the float64 ones by a few percent and from each other by as much."""
    from kltnet_jax.models import refine_sequence

    model, params, _ = _model("triplet", "anisotropic")
    xla = type(model)(RefinerConfig(conv_grad="xla"))
    params = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), params)
    frames = jnp.asarray(rng.random((4, 64, 64)))
    flows = jnp.asarray(rng.normal(0, 0.3, (3, 16, 16, 2)))
    p0 = jnp.asarray(rng.uniform(20, 44, (6, 2)))

    def loss(m, p):
        u = refine_sequence(lambda *a: m.apply(p, *a), frames, flows, p0)
        return jnp.sum(u.positions**2) + jnp.sum(u.raw**2)

    (la, ga), (lb, gb) = (jax.jit(jax.value_and_grad(lambda p, m=m: loss(m, p)))(params) for m in (model, xla))
    assert ga["params"]["FeatEnc"]["conv0"]["kernel"].dtype == jnp.float64
    np.testing.assert_allclose(float(la), float(lb), rtol=1e-12)
    for a, b in zip(jax.tree.leaves(ga), jax.tree.leaves(gb)):
        # Sums in another order: agreement relative to the leaf's largest entry.
        a, b = np.asarray(a), np.asarray(b)
        assert np.abs(a - b).max() <= 1e-10 * np.abs(b).max() + 1e-12


@pytest.mark.parametrize("shape", [(3, 15, 15, 16, 16), (2, 7, 7, 32, 32), (2, 8, 9, 3, 5)])
def test_conv2d_valid_matches_lax_and_its_gradients(rng, shape):
    from jax import lax

    from kltnet_jax.ops import conv2d_valid

    N, H, W, ci, co = shape
    x = jnp.asarray(rng.normal(size=(N, H, W, ci)).astype(np.float32))
    w = jnp.asarray(rng.normal(size=(3, 3, ci, co)).astype(np.float32))
    ref = lambda x, w: lax.conv_general_dilated(x, w, (2, 2), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC"))  # noqa: E731
    ct = jnp.asarray(rng.normal(size=ref(x, w).shape).astype(np.float32))
    np.testing.assert_allclose(np.asarray(conv2d_valid(x, w, 2)), np.asarray(ref(x, w)), rtol=1e-5, atol=1e-5)
    g1 = jax.grad(lambda x, w: jnp.sum(ref(x, w) * ct), (0, 1))(x, w)
    g2 = jax.grad(lambda x, w: jnp.sum(conv2d_valid(x, w, 2) * ct), (0, 1))(x, w)
    for a, b in zip(g1, g2):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-4)


def _stripe_patch(centre, r=R):
    """Texture much stronger along x than along y, rotated by 30 deg: the LK estimate is far more
    certain across the stripes than along them, in a known direction."""
    h = (r - 1) // 2
    d = np.arange(-h, h + 1, dtype=np.float64)
    y, x = np.meshgrid(d + centre[1], d + centre[0], indexing="ij")
    c, s = np.cos(np.pi / 6), np.sin(np.pi / 6)
    u, v = c * x + s * y, -s * x + c * y
    return 0.5 + 0.25 * np.sin(0.6 * u) * np.cos(0.05 * v) + 0.08 * np.sin(0.3 * v)


def test_hessian_weights_are_the_inverse_covariance_of_the_lk_estimate(x64):
    """Outside oracle: the empirical covariance C of LK offsets over 400 noise draws.  W (the
    Hessian readout, gain 1, no floor) is a Cramer-Rao bound, so C^-1 may only be smaller: W must
    share C^-1's principal axes (within 3 deg) and stay above it, within 2.5x, along both
    (measured: 1.2x on the strong axis, 1.7x / 2.1x on the weak one at noise 0.01 / 0.02: the
    noise of the template's own gradients costs the weak axis more than the bound says).  Removing
    that noise's mean energy (``lk_information``) matters on the weak axis (without it: 2.0x /
    3.1x).  Quadrupling the noise variance divides W by ~4."""
    from kltnet_jax.models._refiner import lk_information
    from kltnet_jax.ops import lk_align_batch

    shift = np.array([0.3, -0.2])
    t0, x0 = _stripe_patch((0.0, 0.0)), _stripe_patch(shift)
    rng = np.random.default_rng(0)
    n, N = 400, 21 * 21  # draws, window pixels: W is per unit of the window-mean cost
    trace = {}
    for sigma in (0.01, 0.02):
        t = jnp.asarray(t0[None, None] + sigma * rng.normal(size=(n, 1, R, R)))
        x = jnp.asarray(x0[None] + sigma * rng.normal(size=(n, R, R)))
        res = lk_align_batch(t, x, jnp.zeros((n, 2)), iterations=8, min_eig=0.0)
        off = np.asarray(res.offset)
        np.testing.assert_allclose(off.mean(0), -shift, atol=0.02)
        C_inv = np.linalg.inv(np.cov(off.T))
        W = N * np.asarray(lk_information(res, 1, 1.0, 0.0)).mean(0)
        trace[sigma] = np.trace(W)
        ec, vc = np.linalg.eigh(C_inv)
        ew, vw = np.linalg.eigh(W)
        assert abs(vw[:, 1] @ vc[:, 1]) > np.cos(np.radians(3.0)), (vw, vc)  # same principal axes
        ratio = ew / ec
        assert np.all(ratio > 0.9) and np.all(ratio < 2.5), ratio
        assert ec[1] / ec[0] > 20  # the texture really is anisotropic (measured ~48)
        raw = N * np.asarray(res.hessian / res.cost[:, None, None]).mean(0)
        assert (vc.T @ raw @ vc)[0, 0] / ec[0] > 1.1 * ratio[0]  # the noise term matters on the weak axis
    assert 3.0 < trace[0.01] / trace[0.02] < 5.0, trace


def test_hessian_weights_readout(rng):
    """lk_weights="hessian": W is symmetric positive definite, its trace is the scale, it does
    not depend on ConfDec's parameters, it is small on a flat patch and large on texture, and it
    needs the LK readout."""
    model, params, _ = _model("triplet", "anisotropic")
    cfg = RefinerConfig(lk_iterations=5, lk_template="joint", lk_weights="hessian")
    hess = type(model)(cfg)
    t, _ = _photo_patches((0.0, 0.0))
    z = jnp.zeros((len(t), 2), jnp.float32)
    out = hess.apply(params, t, t, t, z, z)
    W = np.asarray(out.W)
    np.testing.assert_allclose(W, np.swapaxes(W, -1, -2), rtol=1e-6)
    assert np.all(np.linalg.eigvalsh(W) > 0)
    np.testing.assert_allclose(np.asarray(out.scale), np.trace(W, axis1=-2, axis2=-1), rtol=1e-6)
    moved = jax.tree_util.tree_map_with_path(
        lambda p, a: a + 1.0 if "ConfDec" in jax.tree_util.keystr(p) else a, params
    )
    np.testing.assert_array_equal(np.asarray(hess.apply(moved, t, t, t, z, z).W), W)
    # Three flat patches, each with its own faint noise: the template's gradients are noise, which
    # the noise term removes (left in, W would be ~4% of a textured patch's here).
    flat = [
        jnp.full((8, R, R), 0.5, jnp.float32) + 1e-3 * jnp.asarray(rng.normal(size=(8, R, R)), jnp.float32)
        for _ in range(3)
    ]
    z8 = jnp.zeros((8, 2), jnp.float32)
    assert np.median(np.asarray(hess.apply(params, *flat, z8, z8).scale)) < 1e-2 * np.median(np.asarray(out.scale))
    double = type(model)(dataclasses.replace(cfg, lk_weight_gain=2.0))
    np.testing.assert_allclose(np.asarray(double.apply(params, t, t, t, z, z).W), 2 * W, rtol=1e-5)
    with pytest.raises(ValueError, match="lk_iterations"):
        type(model)(dataclasses.replace(cfg, lk_iterations=0)).apply(params, t, t, t, z, z)


def test_hessian_weights_with_the_learned_scale(rng):
    """lk_scale="learned": W is the Hessian W, the scale is ConfDec's (what lk_weights="learned"
    gives), so a tracker drops the same observations; an unknown value is refused."""
    model, params, _ = _model("triplet", "anisotropic")
    params = jax.tree_util.tree_map_with_path(  # a ConfDec whose scale varies between tracks
        lambda p, a: (
            a + 0.05 * jnp.asarray(rng.normal(size=a.shape), a.dtype) if "ConfDec" in jax.tree_util.keystr(p) else a
        ),
        params,
    )
    base = RefinerConfig(lk_iterations=5, lk_template="joint")
    t, _ = _photo_patches((0.3, -0.2))
    z = jnp.zeros((len(t), 2), jnp.float32)
    learned = type(model)(base).apply(params, t, t, t, z, z)
    hess = type(model)(dataclasses.replace(base, lk_weights="hessian")).apply(params, t, t, t, z, z)
    mixed = type(model)(dataclasses.replace(base, lk_weights="hessian", lk_scale="learned")).apply(
        params, t, t, t, z, z
    )
    assert np.ptp(np.asarray(learned.scale)) > 0
    np.testing.assert_array_equal(np.asarray(mixed.scale), np.asarray(learned.scale))
    np.testing.assert_array_equal(np.asarray(mixed.W), np.asarray(hess.W))
    np.testing.assert_array_equal(np.asarray(mixed.offset), np.asarray(learned.offset))
    assert not np.allclose(np.asarray(mixed.W), np.asarray(learned.W))
    with pytest.raises(ValueError, match="lk_scale"):
        type(model)(dataclasses.replace(base, lk_weights="hessian", lk_scale="trace")).apply(params, t, t, t, z, z)


def test_hessian_weights_have_finite_gradients_where_h_is_isotropic():
    """``lk_information`` at an isotropic Hessian (a flat patch's is exactly 0; a plain square
    root of the eigenvalue gap has an infinite slope there, and gave NaN) and at a generic one."""
    from kltnet_jax.models._refiner import lk_information
    from kltnet_jax.ops import LKResult

    H = jnp.asarray([[[1.0, 0.0], [0.0, 1.0]], [[0.0, 0.0], [0.0, 0.0]], [[2.0, 0.3], [0.3, 0.5]]], jnp.float32)
    cost = jnp.asarray([0.01, 0.02, 0.01], jnp.float32)

    def total(h, c):
        res = LKResult(jnp.zeros((3, 2)), h, c, jnp.ones(3, bool), c, jnp.zeros((3, 1, 3, 3)))
        return lk_information(res, 2, 1.0, 5e-3).sum()

    for g in jax.grad(total, argnums=(0, 1))(H, cost):
        assert np.all(np.isfinite(np.asarray(g))), g


@pytest.mark.parametrize("lk", [0, 3])
def test_reference_patch_gives_the_same_outputs_and_gradients(rng, lk):
    """X0's features computed once (``reference_patch``) and passed in give what the refiner
    computes from the bare patch: values and parameter gradients, to float32 rounding."""
    from kltnet_jax.models import ReferencePatch, reference_patch

    model, params, _ = _model("triplet", "anisotropic")
    model = model.clone(config=dataclasses.replace(model.config, lk_iterations=lk))
    args = _inputs(rng, batch=(2, 3))

    def loss(p, reference):
        x0 = reference_patch(model, p, args[0]) if reference else args[0]
        out = model.apply(p, x0, *args[1:])
        return jnp.sum(out.offset**2) + jnp.sum(out.W), out

    (la, oa), ga = jax.jit(jax.value_and_grad(lambda p: loss(p, False), has_aux=True))(params)
    (lb, ob), gb = jax.jit(jax.value_and_grad(lambda p: loss(p, True), has_aux=True))(params)
    ref = reference_patch(model, params, args[0])
    assert isinstance(ref, ReferencePatch) and ref.feats.shape[:2] == (2, 3)
    for a, b in zip(jax.tree.leaves(oa), jax.tree.leaves(ob)):
        np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(lb, la, rtol=1e-6)
    assert float(jnp.abs(ga["params"]["FeatEnc"]["conv1"]["kernel"]).max()) > 0
    for a, b in zip(jax.tree.leaves(ga), jax.tree.leaves(gb)):
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-6 * float(jnp.abs(a).max()) + 1e-9)


def test_reference_features_are_used_and_checked(rng):
    """The features passed in are what the refiner correlates against (other features change the
    output), a wrong feature shape is refused, and a two-patch refiner gets no features."""
    from kltnet_jax.models import ReferencePatch, reference_patch

    model, params, apply = _model("triplet", "anisotropic")
    args = _inputs(rng)
    ref = reference_patch(model, params, args[0])
    other = ReferencePatch(ref.patch, ref.feats[::-1])
    assert not np.allclose(apply(params, other, *args[1:]).offset, apply(params, ref, *args[1:]).offset)
    with pytest.raises(ValueError, match="reference features"):
        apply(params, ReferencePatch(ref.patch, ref.feats[..., :3]), *args[1:])
    two, two_params, _ = _model("two", "anisotropic")
    assert reference_patch(two, two_params, args[0]).feats is None
    with pytest.raises(ValueError, match="x0 must be"):
        reference_patch(model, params, args[0][:, :5])
