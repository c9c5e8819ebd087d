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
    assert out is not None  # kh, kw are odd, so at least one term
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
        g,
        w_t,
        (1, 1),
        [(kh - 1, kh - 1 + extra_h), (kw - 1, kw - 1 + extra_w)],
        lhs_dilation=(stride, stride),
        dimension_numbers=_DN,
    )
    # Kernel gradient: batch and channels of x swapped (Ci becomes the batch, N the features),
    # g as an (m, n, N, Co) kernel dilated by the stride.
    xt = jnp.transpose(x, (3, 1, 2, 0))
    gt = jnp.transpose(g, (1, 2, 0, 3))
    dw = lax.conv_general_dilated(xt, gt, (1, 1), "VALID", rhs_dilation=(stride, stride), dimension_numbers=_DN)
    dw = jnp.transpose(dw[:, :kh, :kw, :], (1, 2, 0, 3))
    return dx, dw


conv2d_valid.defvjp(_fwd, _bwd)


# ---------------------------------------------------------------------------------------------
# Strided VALID convolution of a one-channel image as k*k shifted multiply-adds.
#
# XLA:CPU's convolution is several times slower than the shifted multiply-adds when there is a
# single input channel (the refiner's stem), but autodiff of the multiply-adds gives the kernel
# gradient as k*k separate multiply-and-reduce loops over the whole batch, which were a fifth of a
# stage-2 training step.  Here the kernel gradient is one matmul of the stacked taps with the
# output gradient; the forward is the same expression as before, so values are unchanged.


def _taps(x, kh, kw, stride, ho, wo):
    return [
        x[:, i : i + stride * (ho - 1) + 1 : stride, j : j + stride * (wo - 1) + 1 : stride, :]
        for i in range(kh)
        for j in range(kw)
    ]


def _out_size(x, w, stride):
    return (x.shape[1] - w.shape[0]) // stride + 1, (x.shape[2] - w.shape[1]) // stride + 1


def _shifted_sum(x, w, b, stride):
    kh, kw = w.shape[0], w.shape[1]
    ho, wo = _out_size(x, w, stride)
    out = jnp.broadcast_to(b, x.shape[:1] + (ho, wo, w.shape[3]))
    for t, tap in enumerate(_taps(x, kh, kw, stride, ho, wo)):
        out = out + tap * w[t // kw, t % kw, 0][None, None, None, :]
    return out


def conv2d_valid_1ch(
    x: Float[Array, "N H W 1"],
    w: Float[Array, "kh kw 1 Co"],
    b: Float[Array, " Co"],
    stride: int,
    grad: str = "matmul",
) -> Float[Array, "N h w Co"]:
    """``lax.conv_general_dilated(x, w, stride, "VALID") + b`` for a one-channel ``x`` (NHWC/HWIO),
    computed as ``kh * kw`` shifted multiply-adds.  ``grad="matmul"``: the kernel gradient is one
    matmul of the stacked taps with the output gradient (see above); ``"autodiff"``: JAX's
    derivative of the multiply-adds (the original program)."""
    if x.shape[-1] != 1 or w.shape[2] != 1:
        raise ValueError(f"conv2d_valid_1ch: one input channel only, got x {x.shape}, w {w.shape}")
    if grad == "autodiff":
        return _shifted_sum(x, w, b, stride)
    if grad != "matmul":
        raise ValueError(f"conv2d_valid_1ch: grad must be 'matmul' or 'autodiff', got {grad!r}")
    return _conv1ch(x, w, b, stride)


@functools.partial(jax.custom_vjp, nondiff_argnums=(3,))
def _conv1ch(x, w, b, stride):
    return _shifted_sum(x, w, b, stride)


def _conv1ch_fwd(x, w, b, stride):
    return _shifted_sum(x, w, b, stride), (x, w)


def _conv1ch_bwd(stride, res, g):
    x, w = res
    kh, kw, _, co = w.shape
    ho, wo = _out_size(x, w, stride)
    taps = jnp.concatenate(_taps(x, kh, kw, stride, ho, wo), axis=-1)  # (N, ho, wo, kh*kw)
    dw = jnp.einsum("nyxt,nyxc->tc", taps, g).reshape(kh, kw, 1, co)
    db = jnp.sum(g, axis=(0, 1, 2))
    # Input gradient: JAX's own (the multiply-adds are linear in x); XLA drops it when the input
    # needs none, as for image patches.
    (dx,) = jax.vjp(lambda x: _shifted_sum(x, w, jnp.zeros((co,), w.dtype), stride), x)[1](g)
    return dx, dw, db


_conv1ch.defvjp(_conv1ch_fwd, _conv1ch_bwd)
