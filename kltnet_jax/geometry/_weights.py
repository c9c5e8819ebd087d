"""Confidence-weight parameterisation ``W(s, alpha, beta)`` (paper, Sec. "Learning Confidence
Weights via Differentiable Triangulation"), its closed-form square root, and a safe square root
of arbitrary 2x2 PSD matrices.

``W = s R_alpha diag(beta, 1 - beta) R_alpha^T`` with ``s = (1 + |s~|)^sign(s~)``,
``beta = sigmoid(beta~)``, ``alpha = alpha~``.  The square roots are closed form so whitening a
residual never calls a Cholesky factorisation (which fails, or yields NaN gradients, on the zero
weights of masked views).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float


def weight_scale(s_raw: Float[ArrayLike, "..."]) -> Float[Array, "..."]:
    """``s = (1 + |s~|)^sign(s~)``, written branch-wise so it is smooth at ``s~ = 0``.

    For ``s~ >= 0`` this is ``1 + s~``; for ``s~ < 0`` it is ``1 / (1 - s~)``.  Both branches have
    value 1 and slope 1 at zero, so the map is C^1 and strictly increasing onto ``(0, inf)``.
    """
    s_raw = jnp.asarray(s_raw)
    pos = 1.0 + jnp.abs(s_raw)
    return jnp.where(s_raw >= 0, pos, 1.0 / pos)


def _rotation_2d(alpha: Float[ArrayLike, "..."]) -> Float[Array, "... 2 2"]:
    c, s = jnp.cos(alpha), jnp.sin(alpha)
    return jnp.stack([jnp.stack([c, -s], -1), jnp.stack([s, c], -1)], -2)


def _compose(scale, alpha, d0, d1):
    R = _rotation_2d(alpha)
    D = jnp.stack([jnp.stack([d0, jnp.zeros_like(d0)], -1), jnp.stack([jnp.zeros_like(d1), d1], -1)], -2)
    return scale[..., None, None] * (R @ D @ jnp.swapaxes(R, -1, -2))


def weight_matrix(raw: Float[ArrayLike, "... 3"]) -> Float[Array, "... 2 2"]:
    """Anisotropic PD weight from raw network outputs ``raw = (s~, alpha~, beta~)``."""
    raw = jnp.asarray(raw)
    if raw.shape[-1:] != (3,):
        raise ValueError(f"weight_matrix: raw must have shape (..., 3), got {raw.shape}")
    s = weight_scale(raw[..., 0])
    beta = jax.nn.sigmoid(raw[..., 2])
    return _compose(s, raw[..., 1], beta, 1.0 - beta)


def weight_matrix_sqrt(raw: Float[ArrayLike, "... 3"]) -> Float[Array, "... 2 2"]:
    """``W^1/2 = sqrt(s) R diag(sqrt(beta), sqrt(1 - beta)) R^T`` (symmetric square root)."""
    raw = jnp.asarray(raw)
    if raw.shape[-1:] != (3,):
        raise ValueError(f"weight_matrix_sqrt: raw must have shape (..., 3), got {raw.shape}")
    s = weight_scale(raw[..., 0])
    # sigmoid(b) and 1 - sigmoid(b) = sigmoid(-b), each positive: sqrt is smooth.
    return _compose(
        jnp.sqrt(s), raw[..., 1], jnp.sqrt(jax.nn.sigmoid(raw[..., 2])), jnp.sqrt(jax.nn.sigmoid(-raw[..., 2]))
    )


def isotropic_weight_matrix(s_raw: Float[ArrayLike, "..."]) -> Float[Array, "... 2 2"]:
    """Isotropic variant ``W = s I`` with the same scale map as :func:`weight_matrix`."""
    s = weight_scale(jnp.asarray(s_raw))
    # Broadcast explicitly: the project runs with rank promotion set to "raise".
    return s[..., None, None] * jnp.broadcast_to(jnp.eye(2, dtype=s.dtype), s.shape + (2, 2))


def sqrtm_psd_2x2(W: Float[ArrayLike, "... 2 2"]) -> Float[Array, "... 2 2"]:
    """Symmetric square root of a symmetric PSD 2x2 matrix, closed form and NaN-free.

    For PSD ``W`` with ``d = sqrt(det W)`` and ``tau = sqrt(tr W + 2 d)``,
    ``W^1/2 = (W + d I) / tau``.  The zero matrix (a masked view) maps to zero with zero gradient;
    the inner square roots are guarded so neither value nor gradient is ever NaN.
    """
    W = 0.5 * (W + jnp.swapaxes(W, -1, -2))
    det = W[..., 0, 0] * W[..., 1, 1] - W[..., 0, 1] * W[..., 1, 0]
    det = jnp.maximum(det, 0.0)
    tiny = jnp.finfo(W.dtype).tiny
    det_pos = det > tiny
    d = jnp.where(det_pos, jnp.sqrt(jnp.where(det_pos, det, 1.0)), 0.0)
    tau2 = W[..., 0, 0] + W[..., 1, 1] + 2.0 * d
    tau_pos = tau2 > tiny
    tau = jnp.where(tau_pos, jnp.sqrt(jnp.where(tau_pos, tau2, 1.0)), 1.0)
    eye = jnp.broadcast_to(jnp.eye(2, dtype=W.dtype), W.shape)
    out = (W + d[..., None, None] * eye) / tau[..., None, None]
    return jnp.where(tau_pos[..., None, None], out, jnp.zeros_like(out))
