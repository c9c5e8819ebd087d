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
