"""Correlation pyramid + lookup against a direct computation; depthwise conv against lax.conv."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from kltnet_jax.ops import (
    all_pairs_correlation,
    avg_pool2,
    bilinear_sample,
    correlation_pyramid,
    depthwise_conv2d,
    lookup_pyramid,
)


def _direct_lookup(f1, f2, coords, levels, radius):
    """Expected window: for pixel p, level l, offset d: bilinear sample (zero outside) of the
    correlation of f1[p] with pool^l(f2) at (coords_l + d), coords_l = (c + 0.5) / 2^l - 0.5."""
    H, W, _ = f1.shape
    d = np.arange(-radius, radius + 1)
    dy, dx = np.meshgrid(d, d, indexing="ij")
    offs = jnp.asarray(np.stack([dx.ravel(), dy.ravel()], -1), f1.dtype)  # (K, 2), dy-major
    out = []
    g = f2
    for level in range(levels):
        if level > 0:
            g = avg_pool2(g)
        corr = all_pairs_correlation(f1, g)  # (H, W, h, w)
        cl = (coords + 0.5) / 2.0**level - 0.5
        sample = lambda img, c: bilinear_sample(img, c[None, :] + offs, mode="zero")[0]
        out.append(jax.vmap(jax.vmap(sample))(corr, cl))
    return jnp.concatenate(out, -1)


@pytest.mark.parametrize("shape,radius", [((6, 8), 4), ((7, 9), 2), ((5, 4), 3)])
def test_lookup_equals_direct(x64, rng, shape, radius):
    H, W = shape
    C = 16
    f1 = jnp.asarray(rng.normal(size=(H, W, C)))
    f2 = jnp.asarray(rng.normal(size=(H, W, C)))
    # Coordinates inside, near and far outside the map, with fractional parts.
    coords = jnp.asarray(rng.uniform(-radius - 5, max(H, W) + radius + 5, size=(H, W, 2)))
    pyr = correlation_pyramid(f1, f2, levels=2, radius=radius)
    got = lookup_pyramid(pyr, coords, radius=radius)
    want = _direct_lookup(f1, f2, coords, 2, radius)
    assert got.shape == (H, W, 2 * (2 * radius + 1) ** 2)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-10, atol=1e-10)
    # Some windows must be partly outside and some values non-zero, or the test proves little.
    assert np.mean(np.asarray(want) == 0) > 0.05 and np.mean(np.asarray(want) != 0) > 0.05


def test_zero_flow_centre_is_dot_product(rng):
    """At integer coords = the pixel grid, the window centre is <f1[p], f2[p]>/sqrt(C) exactly."""
    H, W, C, r = 5, 6, 32, 4
    f1 = jnp.asarray(rng.normal(size=(H, W, C)), jnp.float32)
    f2 = jnp.asarray(rng.normal(size=(H, W, C)), jnp.float32)
    ys, xs = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    coords = jnp.asarray(np.stack([xs, ys], -1), jnp.float32)
    got = lookup_pyramid(correlation_pyramid(f1, f2, radius=r), coords, radius=r)
    k = 2 * r + 1
    centre = got[..., (k * k) // 2]
    want = np.einsum("ijc,ijc->ij", np.asarray(f1), np.asarray(f2)) / np.sqrt(C)
    np.testing.assert_allclose(np.asarray(centre), want, rtol=1e-5, atol=1e-5)
    # Offset (dx, dy) = (+1, 0) is the right neighbour.
    right = got[:, :-1, (k * k) // 2 + 1]
    want_r = np.einsum("ijc,ijc->ij", np.asarray(f1)[:, :-1], np.asarray(f2)[:, 1:]) / np.sqrt(C)
    np.testing.assert_allclose(np.asarray(right), want_r, rtol=1e-5, atol=1e-5)


def test_lookup_jit_vmap(rng):
    """Batched under vmap + jit, same as per example."""
    B, H, W, C, r = 2, 4, 6, 8, 4
    f1 = jnp.asarray(rng.normal(size=(B, H, W, C)), jnp.float32)
    f2 = jnp.asarray(rng.normal(size=(B, H, W, C)), jnp.float32)
    coords = jnp.asarray(rng.uniform(-3, 8, size=(B, H, W, 2)), jnp.float32)
    fn = jax.jit(jax.vmap(lambda a, b, c: lookup_pyramid(correlation_pyramid(a, b, radius=r), c, radius=r)))
    got = fn(f1, f2, coords)
    for b in range(B):
        one = lookup_pyramid(correlation_pyramid(f1[b], f2[b], radius=r), coords[b], radius=r)
        np.testing.assert_allclose(np.asarray(got[b]), np.asarray(one), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("k", [3, 7])
def test_depthwise_matches_lax(rng, k):
    x = jnp.asarray(rng.normal(size=(2, 9, 11, 5)), jnp.float32)
    w = jnp.asarray(rng.normal(size=(k, k, 5)), jnp.float32)
    b = jnp.asarray(rng.normal(size=(5,)), jnp.float32)
    want = lax.conv_general_dilated(
        x, w[:, :, None, :], (1, 1), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC"), feature_group_count=5
    ) + b.reshape(1, 1, 1, 5)
    got = depthwise_conv2d(x, w, b)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-5)


def test_depthwise_rejects_even_kernel():
    with pytest.raises(ValueError, match="odd"):
        depthwise_conv2d(jnp.zeros((4, 4, 2)), jnp.zeros((2, 2, 2)))
