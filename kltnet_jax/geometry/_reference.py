"""A plain damped Gauss-Newton triangulation loop in jax.numpy, with the analytic Jacobian.

The oracle that tests hold the optimistix solver to, and the baseline the benchmark compares it
with.  Same DLT initialisation, same depth guard, same normal matrix; nothing shared with the
solver beyond :func:`dlt`.  Per track: ``vmap`` it at the call site.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float

from ._triangulation import MIN_DEPTH, dlt


def gauss_newton_step(
    P: Float[Array, "3"],
    x: Float[Array, "n 2"],
    R: Float[Array, "n 3 3"],
    t: Float[Array, "n 3"],
    W: Float[Array, "n 2 2"],
    damping: Float[Array, ""],
) -> Float[Array, "3"]:
    """``P + (sum_j J_j^T W_j J_j + damping I)^-1 sum_j J_j^T W_j (x_j - Pi_j(P))``.

    ``J_j = dPi_j/dP = (1/z) [[1, 0, -u], [0, 1, -v]] R_j`` at ``(u, v) = Pi_j(P)``; views with
    depth below ``MIN_DEPTH`` get zero weight for this step.
    """
    Xc = jnp.einsum("nij,j->ni", R, P) + t
    z = Xc[:, 2]
    front = z > MIN_DEPTH
    z_safe = jnp.where(front, z, 1.0)
    uv = Xc[:, :2] / z_safe[:, None]
    r = jnp.where(front[:, None], x - uv, 0.0)
    eye2 = jnp.broadcast_to(jnp.eye(2, dtype=P.dtype), (x.shape[0], 2, 2))
    dproj = jnp.concatenate([eye2, -uv[:, :, None]], axis=-1) / z_safe[:, None, None]  # (n, 2, 3)
    J = jnp.einsum("nik,nkj->nij", dproj, R)
    Wf = jnp.where(front[:, None, None], W, 0.0)
    H = jnp.einsum("nki,nkl,nlj->ij", J, Wf, J) + damping * jnp.eye(3, dtype=P.dtype)
    g = jnp.einsum("nki,nkl,nl->i", J, Wf, r)
    return P + jnp.linalg.solve(H, g)


def triangulate_reference(
    x: Float[ArrayLike, "n 2"],
    R: Float[ArrayLike, "n 3 3"],
    t: Float[ArrayLike, "n 3"],
    W: Float[ArrayLike, "n 2 2"] | None = None,
    mask: Bool[ArrayLike, " n"] | None = None,
    *,
    iterations: int = 2,
    damping: float | Float[ArrayLike, ""] = 0.1,
    dlt_gradient: bool = False,
) -> Float[ArrayLike, "3"]:
    """One track: DLT, then ``iterations`` damped Gauss-Newton steps (a Python-unrolled loop)."""
    x, R, t = jnp.asarray(x), jnp.asarray(R), jnp.asarray(t)
    n = x.shape[0]
    if W is None:
        W = jnp.broadcast_to(jnp.eye(2, dtype=x.dtype), (n, 2, 2))
    mask = jnp.ones((n,), bool) if mask is None else jnp.asarray(mask)
    x = jnp.where(mask[:, None], x, 0.0)
    W = jnp.where(mask[:, None, None], W, 0.0)
    W = 0.5 * (W + jnp.swapaxes(W, -1, -2))
    P, _ = dlt(x, R, t, mask, differentiable=dlt_gradient)
    damping = jnp.asarray(damping, x.dtype)
    for _ in range(iterations):
        P = gauss_newton_step(P, x, R, t, W, damping)
    return P
