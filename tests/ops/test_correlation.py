"""Correlation pyramid + lookup against NumPy oracles (explicit loops, float64); depthwise conv
against lax.conv."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from kltnet_jax.ops import (
    all_pairs_correlation,
    avg_pool2,
    correlation_pyramid,
    depthwise_conv2d,
    lookup_pyramid,
)

# --- NumPy oracles (float64, nothing from kltnet_jax) -------------------------------------------


def _np_pool(f: np.ndarray, level: int) -> np.ndarray:
    """Level ``l`` of the pyramid written as one block average: cell ``(y, x)`` is the sum of the
    ``2^l x 2^l`` block of ``f`` starting at ``(2^l y, 2^l x)``, pixels beyond the map counting as
    zero, divided by ``4^l``; ``ceil(H / 2^l) x ceil(W / 2^l)`` cells.  (Equal to ``l`` repeated 2x2
    averages of a zero-padded map, which is how the library computes it.)"""
    s = 2**level
    H, W, C = f.shape
    h, w = -(-H // s), -(-W // s)
    out = np.zeros((h, w, C))
    for y in range(h):
        for x in range(w):
            for a in range(s):
                for b in range(s):
                    if s * y + a < H and s * x + b < W:
                        out[y, x] += f[s * y + a, s * x + b]
    return out / s**2


def _np_corr(f1: np.ndarray, g: np.ndarray) -> np.ndarray:
    """``corr[i, j, y, x] = <f1[i, j], g[y, x]> / sqrt(C)``."""
    return np.einsum("ijc,yxc->ijyx", f1, g) / np.sqrt(f1.shape[-1])


def _np_bilinear_zero(img: np.ndarray, px: float, py: float) -> float:
    """Bilinear interpolation of a 2-D ``img`` at ``(px, py)`` (x = column), zero outside."""
    h, w = img.shape
    x0, y0 = int(np.floor(px)), int(np.floor(py))
    fx, fy = px - x0, py - y0
    acc = 0.0
    for yy, wy in ((y0, 1.0 - fy), (y0 + 1, fy)):
        for xx, wx in ((x0, 1.0 - fx), (x0 + 1, fx)):
            if 0 <= yy < h and 0 <= xx < w:
                acc += wy * wx * img[yy, xx]
    return acc


def _np_lookup(f1, f2, coords, levels, radius):
    """Channel ``l * k^2 + (dy + r) * k + (dx + r)`` (``k = 2r + 1``) of pixel ``(i, j)``: the level-``l``
    correlation of ``f1[i, j]`` with the pooled ``f2``, bilinearly sampled (zero outside) at
    ``(c + 0.5) / 2^l - 0.5 + (dx, dy)``, ``c = coords[i, j]`` (x, y)."""
    H, W, _ = f1.shape
    k = 2 * radius + 1
    out = np.zeros((H, W, levels * k * k))
    for level in range(levels):
        corr = _np_corr(f1, _np_pool(f2, level))
        s = 2.0**level
        for i in range(H):
            for j in range(W):
                cx = (coords[i, j, 0] + 0.5) / s - 0.5
                cy = (coords[i, j, 1] + 0.5) / s - 0.5
                for dy in range(-radius, radius + 1):
                    for dx in range(-radius, radius + 1):
                        ch = level * k * k + (dy + radius) * k + (dx + radius)
                        out[i, j, ch] = _np_bilinear_zero(corr[i, j], cx + dx, cy + dy)
    return out


def _features(rng, H, W, C=16):
    return rng.normal(size=(H, W, C)), rng.normal(size=(H, W, C))


def test_pool_and_all_pairs_match_numpy(x64, rng):
    """The two building blocks on odd and even sizes (odd: the far border averages in zeros)."""
    for H, W in ((7, 9), (6, 8), (5, 4)):
        f1, f2 = _features(rng, H, W)
        np.testing.assert_allclose(np.asarray(avg_pool2(jnp.asarray(f2))), _np_pool(f2, 1), rtol=1e-12, atol=1e-12)
        got = all_pairs_correlation(jnp.asarray(f1), jnp.asarray(f2))
        assert got.dtype == jnp.float64
        np.testing.assert_allclose(np.asarray(got), _np_corr(f1, f2), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("shape,radius,levels", [((6, 8), 4, 2), ((7, 9), 2, 3), ((5, 4), 3, 2)])
def test_pyramid_volumes_match_numpy(x64, rng, shape, radius, levels):
    """Level ``l``: ``(H*W, h_l + 2p, w_l + 2p)``, entry ``[i*W + j, p + y, p + x]`` the correlation with
    the pooled ``f2``, zeros in the padding ``p = 2r + 2``."""
    H, W = shape
    f1, f2 = _features(rng, H, W)
    pyr = correlation_pyramid(jnp.asarray(f1), jnp.asarray(f2), levels=levels, radius=radius)
    assert len(pyr) == levels
    p = 2 * radius + 2
    for level, vol in enumerate(pyr):
        want = _np_corr(f1, _np_pool(f2, level))  # (H, W, h, w)
        h, w = want.shape[2:]
        assert vol.shape == (H * W, h + 2 * p, w + 2 * p) and vol.dtype == jnp.float64
        vol = np.asarray(vol)
        np.testing.assert_allclose(vol[:, p : p + h, p : p + w], want.reshape(H * W, h, w), rtol=1e-12, atol=1e-12)
        border = np.ones(vol.shape[1:], bool)
        border[p : p + h, p : p + w] = False
        assert np.all(vol[:, border] == 0)


@pytest.mark.parametrize("shape,radius,levels", [((6, 8), 4, 2), ((7, 9), 2, 3), ((5, 4), 3, 2)])
def test_lookup_matches_numpy(x64, rng, shape, radius, levels):
    H, W = shape
    f1, f2 = _features(rng, H, W)
    # Coordinates inside, near and far outside the map, with fractional parts; a quarter of them
    # on the integer grid (zero fractional part: the floor's edge case).
    coords = rng.uniform(-radius - 5, max(H, W) + radius + 5, size=(H, W, 2))
    on_grid = rng.random((H, W)) < 0.25
    coords[on_grid] = np.round(coords[on_grid])
    pyr = correlation_pyramid(jnp.asarray(f1), jnp.asarray(f2), levels=levels, radius=radius)
    got = np.asarray(lookup_pyramid(pyr, jnp.asarray(coords), radius=radius))
    want = _np_lookup(f1, f2, coords, levels, radius)
    assert got.shape == (H, W, levels * (2 * radius + 1) ** 2)
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10)
    # Some windows must be partly outside and some values non-zero, or the test proves little.
    assert np.mean(want == 0) > 0.05 and np.mean(want != 0) > 0.05


def _bf16_round(x: np.ndarray) -> np.ndarray:
    """Round float32 values to the nearest bfloat16 (ties to even) by bit manipulation: keep the
    top 16 bits of the float32 pattern after adding half an ulp of bfloat16 (plus the tie bit)."""
    bits = np.asarray(x, np.float32).view(np.uint32).astype(np.uint64)
    bits = (bits + 0x7FFF + ((bits >> 16) & 1)) & 0xFFFF0000
    return bits.astype(np.uint32).view(np.float32).astype(np.float64)


@pytest.mark.parametrize("rounded", [False, True], ids=["xla-bf16", "f32-of-rounded"])
def test_bf16_pyramid_is_bf16_inputs_f32_sums(rng, monkeypatch, rounded):
    """``compute_dtype="bfloat16"`` means: inputs rounded to bfloat16, products summed in float32.
    Both ways of computing it (XLA's bfloat16 matmul; a float32 matmul of rounded inputs, chosen on
    CPUs without bfloat16 instructions) equal a float64 matmul of the rounded inputs to float32
    accumulation error, and are visibly not the float32 volume (the rounding happened)."""
    import kltnet_jax.ops._correlation as corr_mod

    monkeypatch.setattr(corr_mod, "_bf16_inputs_f32_matmul", lambda: rounded)
    # C = 64 makes the 1/sqrt(C) scaling exact, and f2 on a 2^-10 grid makes the pooled sums
    # exact, so the oracle rounds the very float32 values the library rounds (a one-ulp difference
    # there can flip a bfloat16 rounding, an error of ~1e-3 that is not the matmul's).
    H, W, C, levels, r = 12, 10, 64, 2, 3
    f1 = rng.normal(size=(H, W, C)).astype(np.float32)
    f2 = (np.round(rng.normal(size=(H, W, C)) * 1024) / 1024).astype(np.float32)
    got = jax.jit(lambda a, b: correlation_pyramid(a, b, levels=levels, radius=r, compute_dtype="bfloat16"))(
        jnp.asarray(f1), jnp.asarray(f2)
    )
    full = correlation_pyramid(jnp.asarray(f1), jnp.asarray(f2), levels=levels, radius=r)
    p = 2 * r + 2
    a = _bf16_round(f1 / np.float32(np.sqrt(C)))
    g = f2
    for level, (vol, vol32) in enumerate(zip(got, full)):
        if level:
            g = np.asarray(avg_pool2(jnp.asarray(g)))  # float32 pooling, as the library does
        h, w = g.shape[:2]
        assert vol.dtype == jnp.float32
        want = np.einsum("ijc,yxc->ijyx", a, _bf16_round(g)).reshape(H * W, h, w)
        inner = np.asarray(vol)[:, p : p + h, p : p + w]
        scale = np.abs(want).max()
        assert np.abs(inner - want).max() < 1e-5 * scale
        assert np.abs(np.asarray(vol32)[:, p : p + h, p : p + w] - inner).max() > 1e-3 * scale


def test_bf16_matmul_choice_follows_the_cpu(monkeypatch):
    """By default XLA's bfloat16 matmul runs everywhere (the reference numbers); ``auto`` takes the
    float32-of-rounded path exactly on the CPU backend of a CPU without bfloat16 instructions;
    ``xla`` / ``rounded`` force either path; other values are rejected."""
    import kltnet_jax.ops._correlation as corr_mod

    for has, backend, want in ((False, "cpu", True), (True, "cpu", False), (False, "gpu", False)):
        monkeypatch.setattr(corr_mod, "cpu_has_bf16_matmul", lambda has=has: has)
        monkeypatch.setattr(corr_mod.jax, "default_backend", lambda backend=backend: backend)
        assert corr_mod._bf16_inputs_f32_matmul() is False
        for mode, forced in (("xla", False), ("rounded", True), ("auto", want)):
            monkeypatch.setenv(corr_mod.BF16_MATMUL_ENV, mode)
            assert corr_mod._bf16_inputs_f32_matmul() is forced
        monkeypatch.delenv(corr_mod.BF16_MATMUL_ENV)
    monkeypatch.setenv(corr_mod.BF16_MATMUL_ENV, "fast")
    with pytest.raises(ValueError, match="KLTNET_JAX_BF16_MATMUL"):
        corr_mod._bf16_inputs_f32_matmul()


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
