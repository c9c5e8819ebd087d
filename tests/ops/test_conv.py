"""ops._conv: the one-channel strided convolution as shifted multiply-adds, against
``lax.conv_general_dilated`` (values and all three gradients) for both gradient programs."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from kltnet_jax.ops import conv2d_valid_1ch


@pytest.mark.parametrize("grad", ["matmul", "autodiff"])
@pytest.mark.parametrize("shape", [(3, 31, 31, 3, 2, 16), (2, 9, 12, 3, 3, 5), (2, 8, 8, 2, 1, 4)])
def test_conv2d_valid_1ch_matches_lax_values_and_gradients(x64, grad, shape):
    N, H, W, k, stride, co = shape
    rng = np.random.default_rng(sum(shape))
    x = jnp.asarray(rng.normal(size=(N, H, W, 1)))
    w = jnp.asarray(rng.normal(size=(k, k, 1, co)))
    b = jnp.asarray(rng.normal(size=(co,)))

    def ref(x, w, b):
        y = lax.conv_general_dilated(x, w, (stride, stride), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC"))
        return y + b.reshape(1, 1, 1, -1)

    ct = jnp.asarray(rng.normal(size=ref(x, w, b).shape))
    np.testing.assert_allclose(conv2d_valid_1ch(x, w, b, stride, grad), ref(x, w, b), rtol=1e-12, atol=1e-12)
    g_ref = jax.grad(lambda *a: jnp.sum(ref(*a) * ct), (0, 1, 2))(x, w, b)
    g = jax.jit(jax.grad(lambda *a: jnp.sum(conv2d_valid_1ch(*a, stride, grad) * ct), (0, 1, 2)))(x, w, b)
    for name, a, e in zip("xwb", g, g_ref):
        np.testing.assert_allclose(a, e, rtol=1e-11, atol=1e-11, err_msg=name)


def test_conv2d_valid_1ch_forward_is_the_same_program_for_both_gradients(rng):
    """The kernel-gradient rewrite leaves the forward untouched: bitwise equal values in float32."""
    x = jnp.asarray(rng.random((4, 31, 31, 1)).astype(np.float32))
    w = jnp.asarray(rng.normal(size=(3, 3, 1, 16)).astype(np.float32))
    b = jnp.asarray(rng.normal(size=(16,)).astype(np.float32))
    a = jax.jit(lambda *v: conv2d_valid_1ch(*v, 2, "matmul"))(x, w, b)
    e = jax.jit(lambda *v: conv2d_valid_1ch(*v, 2, "autodiff"))(x, w, b)
    np.testing.assert_array_equal(a, e)


def test_conv2d_valid_1ch_refuses_bad_input():
    x = jnp.zeros((1, 9, 9, 2))
    with pytest.raises(ValueError, match="one input channel"):
        conv2d_valid_1ch(x, jnp.zeros((3, 3, 2, 4)), jnp.zeros(4), 2)
    with pytest.raises(ValueError, match="grad must be"):
        conv2d_valid_1ch(x[..., :1], jnp.zeros((3, 3, 1, 4)), jnp.zeros(4), 2, "fast")
