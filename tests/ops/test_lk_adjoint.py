"""Both adjoints of the LK alignment against central finite differences, in float64.

``unrolled`` is the derivative of the program as written (a few iterations from a given start);
``implicit`` is the derivative of the converged alignment, which the finite differences of a
converged program approximate.  Every check is a directional derivative along random directions of
the templates, the patch and the start, on textured patches with border masks (the LK's masked
path) and without.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import skimage.data

from kltnet_jax.ops import extract_patches, lk_align_batch

R = 31


def _problem(rng, masked: bool):
    """Four tracks on a photograph, two templates each (X_{j-1}, X0), the current patch shifted
    by a sub-pixel motion; with ``masked`` the first track's patches lose a border strip."""
    img = jnp.asarray(skimage.data.camera().astype(np.float64) / 255.0)
    pts = np.array([[120.5, 140.0], [300.0, 220.0], [400.0, 330.0], [210.0, 400.0]])
    shift = rng.uniform(-1.2, 1.2, (4, 2))
    ref = extract_patches(img, jnp.asarray(pts), R)[0]
    prev = extract_patches(img, jnp.asarray(pts + 0.25 * shift), R)[0]
    cur = extract_patches(img, jnp.asarray(pts + shift), R)[0]
    template = jnp.stack([prev, ref], axis=1)
    tm = pm = None
    if masked:
        tm = np.ones((4, 2, R, R))
        tm[0, :, :, :4] = 0.0
        pm = np.ones((4, R, R))
        pm[0, :3, :] = 0.0
        tm, pm = jnp.asarray(tm), jnp.asarray(pm)
    return template, cur, jnp.asarray(rng.uniform(-0.3, 0.3, (4, 2))), tm, pm


def _objective(adjoint: str, iterations: int, tm, pm, c_off, c_cost):
    def f(template, patch, offset0):
        res = lk_align_batch(
            template,
            patch,
            offset0,
            iterations=iterations,
            template_mask=tm,
            patch_mask=pm,
            adjoint=adjoint,
        )
        return jnp.sum(c_off * res.offset) + jnp.sum(c_cost * res.cost)

    return f


def _directional_fd(f, args, directions, eps=1e-6):
    plus = f(*(a + eps * d for a, d in zip(args, directions)))
    minus = f(*(a - eps * d for a, d in zip(args, directions)))
    return float((plus - minus) / (2 * eps))


def _directional_grad(f, args, directions):
    g = jax.grad(f, argnums=(0, 1, 2))(*args)
    return float(sum(jnp.sum(gi * di) for gi, di in zip(g, directions)))


@pytest.mark.parametrize("masked", [False, True])
@pytest.mark.parametrize("adjoint,iterations", [("unrolled", 3), ("implicit", 40)])
def test_gradients_equal_finite_differences(x64, rng, masked, adjoint, iterations):
    template, patch, offset0, tm, pm = _problem(rng, masked)
    c_off, c_cost = jnp.asarray(rng.normal(size=(4, 2))), jnp.asarray(rng.normal(size=4))
    # The finite differences of the implicit case are taken on the same, converged program: what
    # the implicit adjoint claims to differentiate.
    f = _objective(adjoint, iterations, tm, pm, c_off, c_cost)
    f_program = _objective("unrolled", iterations, tm, pm, c_off, c_cost)
    res = lk_align_batch(template, patch, offset0, iterations=iterations, template_mask=tm, patch_mask=pm)
    assert bool(jnp.all(res.accepted))
    for _ in range(3):
        dirs = [jnp.asarray(rng.normal(size=a.shape)) for a in (template, patch, offset0)]
        fd = _directional_fd(f_program, (template, patch, offset0), dirs)
        g = _directional_grad(f, (template, patch, offset0), dirs)
        assert abs(g - fd) <= 1e-6 * max(1.0, abs(fd)), (g, fd)


def test_values_are_the_same_for_both_adjoints(x64, rng):
    template, patch, offset0, tm, pm = _problem(rng, True)
    a, b = (
        lk_align_batch(template, patch, offset0, iterations=5, template_mask=tm, patch_mask=pm, adjoint=adj)
        for adj in ("unrolled", "implicit")
    )
    for u, v in zip(a, b):
        np.testing.assert_array_equal(np.asarray(u), np.asarray(v))


def test_implicit_gradient_ignores_the_start_and_unrolled_converges_to_it(x64, rng):
    """At convergence the answer does not depend on where the iterations began: the implicit
    adjoint gives zero there, a short unrolled one does not, and a long unrolled one agrees with
    the implicit adjoint on every input."""
    template, patch, offset0, tm, pm = _problem(rng, False)
    c = jnp.asarray(rng.normal(size=(4, 2)))
    zero = jnp.zeros(4)
    grads = {
        (adj, n): jax.grad(_objective(adj, n, tm, pm, c, zero), argnums=(0, 1, 2))(template, patch, offset0)
        for adj, n in (("implicit", 3), ("unrolled", 3), ("unrolled", 40), ("implicit", 40))
    }
    assert float(jnp.max(jnp.abs(grads["implicit", 3][2]))) == 0.0
    assert float(jnp.max(jnp.abs(grads["unrolled", 3][2]))) > 1e-3
    for u, v in zip(grads["unrolled", 40], grads["implicit", 40]):
        np.testing.assert_allclose(np.asarray(u), np.asarray(v), atol=1e-8)


def test_unknown_adjoint_is_refused():
    t = jnp.zeros((1, 1, R, R))
    with pytest.raises(ValueError, match="adjoint"):
        lk_align_batch(t, t[:, 0], jnp.zeros((1, 2)), adjoint="backprop")


@pytest.mark.parametrize("adjoint", ["unrolled", "implicit"])
def test_masks_carry_no_gradient_to_the_start(rng, adjoint):
    """Which current pixels are real is a fact of the image, not a function of the start: a patch
    that is all replicated border, or half of it, gives finite gradients and none through its mask
    (a 0/1 mask sampled bilinearly at the start made them NaN in training)."""
    template, patch, offset0, _, _ = _problem(rng, False)
    template, patch, offset0 = (a.astype(jnp.float32) for a in (template, patch, offset0))
    pm = np.ones((4, R, R), np.float32)
    pm[0] = 0.0
    pm[1, :, :16] = 0.0

    def f(offset0, patch):
        res = lk_align_batch(template, patch, offset0, iterations=5, patch_mask=jnp.asarray(pm), adjoint=adjoint)
        return jnp.sum(res.offset) + jnp.sum(res.cost)

    for g in jax.grad(f, argnums=(0, 1))(offset0, patch):
        assert np.all(np.isfinite(np.asarray(g)))
