"""Depthwise convolution as shifted multiply-adds (pure jnp).

XLA's CPU backend lowers ``feature_group_count == C`` convolutions to a slow generic loop (measured
on the 2-core dev machine: a 7x7 depthwise conv over 192 channels at 40x30 took ~18-45 ms through
``lax.conv_general_dilated``, ~1.2 ms as the k*k shifted multiply-adds below, which XLA fuses into one
vectorised loop over the channel axis).  Results are identical up to float rounding.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float


def depthwise_conv2d(
    x: Float[Array, "*batch H W C"],
    kernel: Float[Array, "kh kw C"],
    bias: Float[Array, " C"] | None = None,
) -> Float[Array, "*batch H W C"]:
    """'SAME' (zero-padded), stride-1 depthwise convolution: ``out[y, x, c] = sum_ij k[i, j, c] *
    in[y + i - kh//2, x + j - kw//2, c]`` (cross-correlation, as ``lax.conv`` and flax compute it).

    Odd kernel sizes only (so 'SAME' is centred).
    """
    kh, kw = kernel.shape[0], kernel.shape[1]
    if kh % 2 == 0 or kw % 2 == 0:
        raise ValueError(f"depthwise_conv2d: odd kernel sizes only, got {kh}x{kw}")
    H, W = x.shape[-3], x.shape[-2]
    ph, pw = kh // 2, kw // 2
    pad = [(0, 0)] * (x.ndim - 3) + [(ph, ph), (pw, pw), (0, 0)]
    xp = jnp.pad(x, pad)
    lead = (1,) * (x.ndim - 1)  # explicit broadcast shapes (the tests forbid rank promotion)
    out = None
    for i in range(kh):
        for j in range(kw):
            term = xp[..., i : i + H, j : j + W, :] * kernel[i, j].reshape(lead + (-1,))
            out = term if out is None else out + term
    if bias is not None:
        out = out + bias.reshape(lead + (-1,))
    return out


# ---------------------------------------------------------------------------------------------
# Strided VALID convolution whose gradients are themselves plain NHWC/HWIO convolutions.
#
# XLA:CPU sends a convolution to its fast (Eigen) kernel only in canonical layouts, and its
# canonicalisation pass visits the entry computation only; the transposes JAX emits for the
# gradients of a strided convolution are non-canonical (jax-ml/jax#12868), so inside a
# ``lax.scan`` body (stage-2 training) they run as XLA's naive loop.  Here both gradients are
# written as forward NHWC/HWIO convolutions (input: lhs dilation = stride and the flipped,
# transposed kernel; kernel: the input with its batch and channel axes swapped, dilated output
# gradient as the kernel), which XLA keeps on the fast path anywhere.  Same maths as
# ``lax.conv_general_dilated``'s own transpose rules, so values agree to float rounding.

import functools  # noqa: E402

import jax  # noqa: E402
from jax import lax  # noqa: E402

_DN = ("NHWC", "HWIO", "NHWC")


def _conv(x, w, stride):
    return lax.conv_general_dilated(x, w, (stride, stride), "VALID", dimension_numbers=_DN)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def conv2d_valid(x: Float[Array, "N H W Ci"], w: Float[Array, "kh kw Ci Co"], stride: int) -> Float[Array, "N h w Co"]:
    """``lax.conv_general_dilated(x, w, (stride, stride), "VALID")`` in NHWC/HWIO (cross-correlation,
    as flax's ``nn.Conv``), with canonical-layout gradients (see above)."""
    return _conv(x, w, stride)


def _fwd(x, w, stride):
    return _conv(x, w, stride), (x, w)


def _bwd(stride, res, g):
    x, w = res
    kh, kw = w.shape[0], w.shape[1]
    H, W = x.shape[1], x.shape[2]
    m, n = g.shape[1], g.shape[2]
    # Input gradient: full correlation of the stride-dilated g with the flipped kernel (I <-> O).
    extra_h = H - ((m - 1) * stride + 1) - (kh - 1)
    extra_w = W - ((n - 1) * stride + 1) - (kw - 1)
    w_t = jnp.swapaxes(w[::-1, ::-1], 2, 3)
    dx = lax.conv_general_dilated(
        g, w_t, (1, 1), [(kh - 1, kh - 1 + extra_h), (kw - 1, kw - 1 + extra_w)],
        lhs_dilation=(stride, stride), dimension_numbers=_DN,
    )
    # Kernel gradient: batch and channels of x swapped (Ci becomes the batch, N the features),
    # g as an (m, n, N, Co) kernel dilated by the stride.
    xt = jnp.transpose(x, (3, 1, 2, 0))
    gt = jnp.transpose(g, (1, 2, 0, 3))
    dw = lax.conv_general_dilated(xt, gt, (1, 1), "VALID", rhs_dilation=(stride, stride), dimension_numbers=_DN)
    dw = jnp.transpose(dw[:, :kh, :kw, :], (1, 2, 0, 3))
    return dx, dw


conv2d_valid.defvjp(_fwd, _bwd)
