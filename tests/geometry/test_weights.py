import jax
import jax.numpy as jnp
import jaxtyping
import numpy as np
import pytest
import scipy.linalg

from kltnet_jax.geometry import (
    isotropic_weight_matrix,
    sqrtm_psd_2x2,
    weight_matrix,
    weight_matrix_sqrt,
    weight_scale,
)


def _raw(rng, n=500):
    return rng.normal(size=(n, 3)) * np.array([3.0, 3.0, 4.0])


def test_weight_matrix_pd_and_trace_is_s(x64, rng):
    """tr(R diag(b, 1-b) R^T) = 1, so tr W = s; both eigenvalues s*b, s*(1-b) are positive."""
    raw = _raw(rng)
    W = np.asarray(weight_matrix(raw))
    s = np.asarray(weight_scale(raw[:, 0]))
    np.testing.assert_allclose(np.trace(W, axis1=-2, axis2=-1), s, rtol=1e-12)
    np.testing.assert_allclose(W, np.swapaxes(W, -1, -2), atol=1e-15)
    assert np.all(np.linalg.eigvalsh(W) > 0)
    beta = 1 / (1 + np.exp(-raw[:, 2]))
    np.testing.assert_allclose(
        np.sort(np.linalg.eigvalsh(W), -1),
        np.sort(np.stack([s * beta, s * (1 - beta)], -1), -1),
        rtol=1e-9,
    )


def test_weight_scale_matches_paper(x64):
    s_raw = np.array([-3.0, -0.5, 0.0, 0.5, 3.0])
    np.testing.assert_allclose(weight_scale(s_raw), (1 + np.abs(s_raw)) ** np.sign(s_raw))


def test_weight_sqrt_squares_to_w(x64, rng):
    raw = _raw(rng)
    S = np.asarray(weight_matrix_sqrt(raw))
    np.testing.assert_allclose(S @ S, weight_matrix(raw), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(S, np.swapaxes(S, -1, -2), atol=1e-15)


def test_isotropic(x64):
    W = isotropic_weight_matrix(np.array([0.0, 1.0]))
    np.testing.assert_allclose(W, [np.eye(2), 2 * np.eye(2)])


def test_sqrtm_psd_matches_scipy(x64, rng):
    W = np.asarray(weight_matrix(_raw(rng, 100)))
    ours = np.asarray(sqrtm_psd_2x2(W))
    ref = np.stack([scipy.linalg.sqrtm(w).real for w in W])
    np.testing.assert_allclose(ours, ref, rtol=1e-8, atol=1e-10)
    # Rank one (a direction-only weight): sqrt(a a^T) = a a^T / |a|.
    a = np.array([0.6, 0.8])
    np.testing.assert_allclose(sqrtm_psd_2x2(np.outer(a, a) * 4), np.outer(a, a) * 2, atol=1e-12)


@pytest.mark.parametrize("fn", [sqrtm_psd_2x2, lambda W: sqrtm_psd_2x2(W) @ sqrtm_psd_2x2(W)])
def test_sqrtm_finite_grads_at_zero(x64, fn):
    W0 = jnp.zeros((2, 2))
    np.testing.assert_array_equal(sqrtm_psd_2x2(W0), np.zeros((2, 2)))
    g = jax.grad(lambda W: jnp.sum(fn(W) * jnp.arange(4.0).reshape(2, 2)))(W0)
    assert np.all(np.isfinite(g))


def test_weight_grads_finite(x64, rng):
    raw = jnp.asarray(_raw(rng, 50))
    for f in (weight_matrix, weight_matrix_sqrt):
        g = jax.grad(lambda r, f=f: jnp.sum(f(r) ** 2))(raw)
        assert np.all(np.isfinite(g))
    # Scale map is C^1 at s~ = 0 (slope 1 from both sides).
    g = jax.vmap(jax.grad(weight_scale))(jnp.array([-1e-9, 0.0, 1e-9]))
    np.testing.assert_allclose(g, 1.0, rtol=1e-6)


def test_weight_matrix_rejects_bad_shape():
    # ValueError from the function; TypeCheckError (also naming it) under the jaxtyping hook.
    with pytest.raises((ValueError, jaxtyping.TypeCheckError), match="raw"):
        weight_matrix(jnp.zeros((4, 2)))
