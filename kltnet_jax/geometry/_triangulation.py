"""Differentiable multi-view triangulation: DLT initialisation, then damped Gauss-Newton.

Paper, Sec. "Learning Confidence Weights via Differentiable Triangulation".  For one track with
views ``j`` (normalised coordinates ``x_j``, world-to-camera poses ``(R_j, t_j)``, weights ``W_j``)

    E(P) = sum_j (x_j - Pi_j(P))^T W_j (x_j - Pi_j(P)),      Pi_j(P) = X_c[:2] / X_c[2],
                                                              X_c = R_j P + t_j,

is minimised from the DLT point by ``iterations`` updates
``P <- P + (sum_j J_j^T W_j J_j + damping I)^-1 sum_j J_j^T W_j (x_j - Pi_j(P))``.

The updates run on optimistix: a Gauss-Newton solver with optimistix's damped-Newton descent and
a fixed step, on the whitened residuals ``W_j^1/2 (x_j - Pi_j(P))``.  Two details of optimistix
0.1 shape the construction (both checked against :func:`triangulate_reference` in the tests):

- ``DampedNewtonDescent`` takes its Levenberg-Marquardt parameter from the search's step size as
  ``lambda = 1 / step_size``, so the fixed step is ``LearningRate(1 / damping)``, not 1.
- A Gauss-Newton solver's first step only evaluates the residual and Jacobian at ``y0``; each
  later step moves by the descent computed in the step before.  ``iterations`` updates therefore
  need ``max_steps = iterations + 1``, and the tolerances are zero so that the Cauchy test
  (``|dy| < atol + rtol |y|``) can never pass and stop the sequence early (0 / 0 is NaN, and
  NaN < 1 is false).

Adjoints.  ``"unrolled"`` (the default, the paper's solver) differentiates the finite sequence of
updates (optimistix's loop written out step by step, :class:`UnrolledAdjoint`; ``"checkpointed"``
is the same derivative through ``optx.RecursiveCheckpointAdjoint``, slower but with memory and
compile time independent of the step count, and what ``"unrolled"`` falls back to beyond
``UNROLL_MAX_STEPS``); because the damping is fixed, a global scale of all ``W_j`` changes the result, which is
what makes the scale of the predicted weights learnable:
``sum_j <dL/dW_j, W_j> = -damping dL/d(damping)``.  ``"implicit"`` differentiates the optimality
condition of the minimiser (optimistix's ``ImplicitAdjoint``): memory-cheap, exact only at
convergence, and blind to the global scale of ``W``.

Degenerate inputs (zero baseline, one unmasked view, points at infinity or behind a camera, all
weights zero) give finite values and finite gradients and are flagged ``valid = False``.  Views
whose current depth is below ``MIN_DEPTH`` drop out of that update (residual and Jacobian zero),
so a point behind a camera never divides by a near-zero depth.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
from jaxtyping import Array, ArrayLike, Bool, Float, Int, PyTree, Scalar

from ._weights import sqrtm_psd_2x2

# Depth (same unit as t) below which a view is treated as "not in front of the camera".
MIN_DEPTH = 1e-4

Adjoint = Literal["unrolled", "implicit", "checkpointed"]


class TriangulationResult(eqx.Module):
    """Triangulated point with diagnostics (leading batch dims as the inputs').

    - ``point``: the refined point ``P*`` (world frame).
    - ``point_dlt``: the DLT initialisation ``P^(0)`` (a fallback point at depth 1 on the first
      unmasked view's ray when the DLT is degenerate).
    - ``valid``: at least two views with non-zero weight, DLT point finite and not at infinity,
      ``P*`` finite and in front of every active view, and the undamped normal matrix not rank
      deficient (``lambda_min / lambda_max > 100 eps``; zero baseline fails here).
    - ``num_views``: views that are unmasked and have non-zero weight.
    - ``depths``: z-depth of ``P*`` in every view (masked ones included).
    - ``normal_eigenvalues``: ascending eigenvalues of ``sum_j J_j^T W_j J_j`` at ``P*`` (without
      damping).  At small baselines the smallest one (the depth direction) is far below
      ``damping``, so a few damped updates barely move depth away from the DLT point unless the
      weights' scale is large: the mechanism that makes the scale of ``W`` identifiable.
    - ``cost``: ``E(P*)``.
    - ``dlt_cost``: ``E(P^(0))``.
    """

    point: Float[Array, "*batch 3"]
    point_dlt: Float[Array, "*batch 3"]
    valid: Bool[Array, "*batch"]
    num_views: Int[Array, "*batch"]
    depths: Float[Array, "*batch views"]
    normal_eigenvalues: Float[Array, "*batch 3"]
    cost: Float[Array, "*batch"]
    dlt_cost: Float[Array, "*batch"]


# ---------------------------------------------------------------------------------------------
# Solver: Gauss-Newton with a damped-Newton descent and a fixed step.


def _silent(**kwargs: Any) -> None:
    del kwargs


class FixedDampedGaussNewton(optx.AbstractGaussNewton):
    """Gauss-Newton whose every step is ``-(J^T J + damping I)^-1 J^T r`` (never adapted).

    With ``DampedNewtonDescent`` the damping is ``1 / step_size``; a ``LearningRate`` search
    accepts every step, so the damping stays exactly ``damping``.
    """

    # Termination: zero tolerances never pass the Cauchy test, so max_steps alone stops it.
    rtol: float
    atol: float
    norm: Callable[[PyTree], Scalar]
    # Step: damped Newton direction, fixed step size 1 / damping.
    descent: optx.DampedNewtonDescent
    search: optx.LearningRate
    verbose: Callable[..., None]

    def __init__(
        self,
        damping: Float[Array, ""] | float,
        linear_solver: lx.AbstractLinearSolver = lx.QR(),
    ):
        self.rtol = 0.0
        self.atol = 0.0
        self.norm = optx.max_norm
        self.descent = optx.DampedNewtonDescent(linear_solver=linear_solver)
        self.search = optx.LearningRate(1.0 / jnp.asarray(damping))
        self.verbose = _silent


# ---------------------------------------------------------------------------------------------
# Per-track pieces.


def _camera_points(P: Float[Array, "3"], R: Float[Array, "n 3 3"], t: Float[Array, "n 3"]):
    return jnp.einsum("nij,j->ni", R, P) + t


def whitened_residuals(
    P: Float[Array, "3"],
    args: tuple[Float[Array, "n 2"], Float[Array, "n 3 3"], Float[Array, "n 3"], Float[Array, "n 2 2"]],
) -> Float[Array, "n 2"]:
    """``W_j^1/2 (x_j - Pi_j(P))``; zero for views where ``P`` is not in front (depth guard)."""
    x, R, t, S = args
    Xc = _camera_points(P, R, t)
    z = Xc[:, 2]
    front = z > MIN_DEPTH
    # Double where: the unselected branch must not produce an infinite gradient either.
    z_safe = jnp.where(front, z, 1.0)
    r = x - Xc[:, :2] / z_safe[:, None]
    r = jnp.where(front[:, None], r, 0.0)
    return jnp.einsum("nij,nj->ni", S, r)


def _dlt_matrix(x, R, t, mask):
    M = jnp.concatenate([R, t[:, :, None]], axis=-1)  # (n, 3, 4)
    rows = jnp.stack(
        [x[:, 0:1] * M[:, 2] - M[:, 0], x[:, 1:2] * M[:, 2] - M[:, 1]], axis=1
    )  # (n, 2, 4), the two independent rows of [x, 1]^T x (M [P, 1]) = 0
    rows = jnp.where(mask[:, None, None], rows, 0.0)
    A = rows.reshape(-1, 4)
    if A.shape[0] < 4:  # one view: pad so the SVD still has a 4-dim right-singular basis
        A = jnp.concatenate([A, jnp.zeros((4 - A.shape[0], 4), A.dtype)], axis=0)
    return A


def dlt(
    x: Float[Array, "n 2"],
    R: Float[Array, "n 3 3"],
    t: Float[Array, "n 3"],
    mask: Bool[Array, " n"],
    *,
    differentiable: bool = False,
) -> tuple[Float[Array, "3"], Bool[Array, ""]]:
    """DLT point from the stacked cross-product rows (SVD), and whether it is usable.

    Masked views contribute zero rows.  A degenerate system (a point at infinity, a repeated
    smallest singular value, non-finite values) returns a fallback point at depth 1 on the ray of
    the first unmasked view and ``ok = False``.  With ``differentiable`` the gradient flows through
    the SVD; a degenerate system is then swapped for a fixed well-separated one before the SVD so
    that its backward pass (which divides by singular-value gaps) cannot produce NaN.
    """
    A = _dlt_matrix(x, R, t, mask)
    eps = jnp.finfo(A.dtype).eps
    gap = lambda s: (s[-2] - s[-1]) > 10 * eps * s[0]
    if differentiable:
        gap_ok = gap(jnp.linalg.svd(jax.lax.stop_gradient(A), compute_uv=False))
        fixed = jnp.zeros_like(A).at[:4, :4].set(jnp.diag(jnp.arange(4.0, 0.0, -1.0, dtype=A.dtype)))
        _, _, vt = jnp.linalg.svd(jnp.where(gap_ok, A, fixed), full_matrices=False)
    else:
        _, s, vt = jnp.linalg.svd(jax.lax.stop_gradient(A), full_matrices=False)
        gap_ok = gap(s)
    v = vt[-1]
    w = v[3]
    finite_ok = (jnp.abs(w) > 1e3 * eps) & gap_ok
    w_safe = jnp.where(finite_ok, w, 1.0)
    P = v[:3] / w_safe
    # Fallback: depth 1 on the ray of the first unmasked view (finite, in front of that camera).
    k = jnp.argmax(mask)
    ray = jnp.concatenate([x[k], jnp.ones((1,), x.dtype)])
    P_fallback = R[k].T @ (ray - t[k])
    ok = finite_ok & jnp.all(jnp.isfinite(P))
    return jnp.where(ok, P, jax.lax.stop_gradient(P_fallback)), ok


def _unrolled_while_loop(cond_fun, body_fun, init_val, *, max_steps: int):
    """``while_loop`` with a static trip count, written out: every step is a plain traced step.

    Same semantics as optimistix's loop (a step only takes effect while ``cond_fun`` holds), so
    reverse mode differentiates the finite sequence directly, without the checkpoint buffers and
    dynamic indexing of a checkpointed while loop, and XLA can drop the last step's unused descent.
    """
    carry = init_val
    for _ in range(max_steps):
        keep_going = cond_fun(carry)
        new = body_fun(carry)
        carry = jax.tree.map(lambda a, b, keep_going=keep_going: jnp.where(keep_going, a, b), new, carry)
    return carry


class UnrolledAdjoint(optx.AbstractAdjoint):
    """Differentiate through optimistix's own iterates, with the solver loop unrolled in Python.

    The derivative is the one ``optx.RecursiveCheckpointAdjoint`` computes; the cost differs: for
    the two or three steps of the paper's solver this is several times faster under ``vmap``
    (measured in ``kltnet bench triangulation``).  Needs a static ``max_steps``.
    """

    def apply(self, primal_fn, rewrite_fn, inputs, tags):
        del rewrite_fn, tags
        return primal_fn(inputs + (_unrolled_while_loop,))


# Up to this many solver steps "unrolled" writes the loop out; beyond, it checkpoints (same
# derivative, compile time independent of the step count).
UNROLL_MAX_STEPS = 8


def _make_adjoint(adjoint: Adjoint, iterations: int) -> optx.AbstractAdjoint:
    if adjoint == "unrolled" and iterations + 1 <= UNROLL_MAX_STEPS:
        return UnrolledAdjoint()
    if adjoint in ("unrolled", "checkpointed"):
        return optx.RecursiveCheckpointAdjoint(checkpoints=iterations + 1)
    if adjoint == "implicit":
        # Pseudo-inverse in the cotangent solve: zero weights make the Hessian singular.
        return optx.ImplicitAdjoint(linear_solver=lx.AutoLinearSolver(well_posed=False))
    raise ValueError(f"adjoint must be 'unrolled', 'implicit' or 'checkpointed', got {adjoint!r}")


def _normal_matrix(P, args):
    J = jax.jacfwd(whitened_residuals)(P, args).reshape(-1, 3)
    return J.T @ J


def _solve_one(
    x: Float[Array, "n 2"],
    R: Float[Array, "n 3 3"],
    t: Float[Array, "n 3"],
    W: Float[Array, "n 2 2"],
    mask: Bool[Array, " n"],
    damping: Float[Array, ""],
    *,
    iterations: int,
    adjoint: Adjoint,
    dlt_gradient: bool,
    linear_solver: lx.AbstractLinearSolver,
) -> TriangulationResult:
    dtype = x.dtype
    # Masked views: zero weight, and their (possibly NaN) positions replaced before use.
    x = jnp.where(mask[:, None], x, 0.0)
    W = jnp.where(mask[:, None, None], W, 0.0)
    S = sqrtm_psd_2x2(W)
    active = mask & ((W[:, 0, 0] + W[:, 1, 1]) > 0)
    num_views = jnp.sum(active.astype(jnp.int32))

    P0, dlt_ok = dlt(x, R, t, mask, differentiable=dlt_gradient)
    args = (x, R, t, S)

    if iterations == 0:
        P = P0
    else:
        adj = _make_adjoint(adjoint, iterations)
        # The minimiser does not depend on the damping; the implicit adjoint cannot see it.
        solver_damping = jax.lax.stop_gradient(damping) if adjoint == "implicit" else damping
        sol: optx.Solution[Float[Array, "3"], None] = optx.least_squares(
            whitened_residuals,
            FixedDampedGaussNewton(solver_damping, linear_solver),
            P0,
            args,
            max_steps=iterations + 1,
            adjoint=adj,
            throw=False,
        )
        P = sol.value
    finite = jnp.all(jnp.isfinite(P))
    P = jnp.where(finite, P, P0)

    # Diagnostics: not part of the differentiated computation.
    Ps = jax.lax.stop_gradient(P)
    args_sg = jax.lax.stop_gradient(args)
    depths = _camera_points(Ps, args_sg[1], args_sg[2])[:, 2]
    eig = jnp.linalg.eigvalsh(_normal_matrix(Ps, args_sg))
    cost = jnp.sum(whitened_residuals(Ps, args_sg) ** 2)
    dlt_cost = jnp.sum(whitened_residuals(jax.lax.stop_gradient(P0), args_sg) ** 2)
    in_front = jnp.all(jnp.where(active, depths > MIN_DEPTH, True))
    well_conditioned = eig[0] > 100 * jnp.finfo(dtype).eps * eig[2]
    valid = (num_views >= 2) & dlt_ok & finite & in_front & well_conditioned
    return TriangulationResult(
        point=P,
        point_dlt=P0,
        valid=valid,
        num_views=num_views,
        depths=depths,
        normal_eigenvalues=eig,
        cost=cost,
        dlt_cost=dlt_cost,
    )


# ---------------------------------------------------------------------------------------------
# Public entry points: validation (before tracing), batching, jit.


def _is_concrete(a: Any) -> bool:
    return not isinstance(a, jax.core.Tracer)


def _validate(x, R, t, W, mask, iterations, damping, adjoint):
    """Shapes and values checked in Python, before anything is traced."""
    for name, a in (("x", x), ("R", R), ("t", t)):
        if not hasattr(a, "shape"):
            raise ValueError(f"triangulate: {name} must be an array, got {type(a).__name__}")
    if x.ndim < 2 or x.shape[-1] != 2:
        raise ValueError(f"triangulate: x must have shape (..., N, 2), got {x.shape}")
    batch, n = x.shape[:-2], x.shape[-2]
    if n < 1:
        raise ValueError(f"triangulate: x must hold at least one view, got N = {n}")
    expect = {
        "R": (R, batch + (n, 3, 3)),
        "t": (t, batch + (n, 3)),
    }
    if W is not None:
        expect["W"] = (W, batch + (n, 2, 2))
    if mask is not None:
        expect["mask"] = (mask, batch + (n,))
    for name, (a, shape) in expect.items():
        if not hasattr(a, "shape"):
            raise ValueError(f"triangulate: {name} must be an array, got {type(a).__name__}")
        if tuple(a.shape) != shape:
            if a.ndim >= 1 and len(a.shape) == len(shape) and a.shape[: len(batch)] == batch:
                raise ValueError(
                    f"triangulate: {name} has {a.shape[len(batch)]} views but x has N = {n} "
                    f"(expected shape {shape}, got {tuple(a.shape)})"
                )
            raise ValueError(f"triangulate: {name} must have shape {shape}, got {tuple(a.shape)}")
    if mask is not None and jnp.asarray(mask).dtype != jnp.bool_:
        raise ValueError(f"triangulate: mask must be boolean, got dtype {jnp.asarray(mask).dtype}")
    for name, a in (("R", R), ("t", t)):
        if _is_concrete(a) and not np.all(np.isfinite(np.asarray(a))):
            raise ValueError(f"triangulate: {name} (camera poses) contains non-finite values")
    if not isinstance(iterations, (int, np.integer)) or isinstance(iterations, bool) or iterations < 0:
        raise ValueError(f"triangulate: iterations must be a non-negative int, got {iterations!r}")
    if _is_concrete(damping):
        d = np.asarray(damping)
        if d.shape != () or not np.isfinite(d) or d <= 0:
            raise ValueError(f"triangulate: damping must be a finite positive scalar, got {damping!r}")
    if adjoint not in ("unrolled", "implicit", "checkpointed"):
        raise ValueError(f"triangulate: adjoint must be 'unrolled', 'implicit' or 'checkpointed', got {adjoint!r}")


@eqx.filter_jit
def _batched(x, R, t, W, mask, damping, iterations, adjoint, dlt_gradient, linear_solver):
    def one(x_, R_, t_, W_, m_):
        return _solve_one(
            x_,
            R_,
            t_,
            W_,
            m_,
            damping,
            iterations=iterations,
            adjoint=adjoint,
            dlt_gradient=dlt_gradient,
            linear_solver=linear_solver,
        )

    return jax.vmap(one)(x, R, t, W, mask)


def triangulate_result(
    x: Float[ArrayLike, "*batch views 2"],
    R: Float[ArrayLike, "*batch views 3 3"],
    t: Float[ArrayLike, "*batch views 3"],
    W: Float[ArrayLike, "*batch views 2 2"] | None = None,
    mask: Bool[ArrayLike, "*batch views"] | None = None,
    *,
    iterations: int = 2,
    damping: float | Float[ArrayLike, ""] = 0.1,
    adjoint: Adjoint = "unrolled",
    dlt_gradient: bool = False,
    linear_solver: lx.AbstractLinearSolver = lx.QR(),
) -> TriangulationResult:
    """Triangulate tracks and return the point with diagnostics (see :class:`TriangulationResult`).

    ``x`` are normalised image coordinates (``K^-1 [u, v, 1]``, first two entries), ``(R, t)``
    world-to-camera poses (``X_c = R P + t``), ``W`` symmetric PSD weights (default identity; only
    the symmetric part is used), ``mask`` which views belong to the track (default all).  Leading
    batch dimensions are vmapped.  ``iterations = 0`` returns the DLT point.  ``damping`` is the
    fixed ``lambda`` of the normal matrix ``sum_j J_j^T W_j J_j + lambda I``.  ``adjoint`` selects
    how gradients are computed (module docstring).  ``dlt_gradient`` lets gradients flow through the
    DLT initialisation (stopped by default).  ``linear_solver`` solves the damped least-squares
    system of each step; the default QR factorises the stacked system ``[J; sqrt(damping) I]``
    directly.  Forming the normal equations ``J^T J + damping I`` and solving them by Cholesky
    (``lx.Normal(lx.Cholesky())``) is faster in ``kltnet bench triangulation`` but squares the
    condition number: in float32, a view just in front of a camera (Jacobian ~ 1/depth^2) or a
    large learned weight scale makes the Cholesky of the cotangent solve fail, and lineax's
    transposed solves raise on non-finite output unconditionally, which aborts a training step.

    Raises ``ValueError`` naming the argument for wrong shapes, mismatched view counts,
    non-finite poses (when concrete) and bad options -- before anything is traced.
    """
    _validate(x, R, t, W, mask, iterations, damping, adjoint)
    x = jnp.asarray(x)
    dtype = jnp.result_type(x.dtype, jnp.asarray(R).dtype, jnp.asarray(t).dtype, float)
    x = x.astype(dtype)
    R = jnp.asarray(R, dtype)
    t = jnp.asarray(t, dtype)
    batch, n = x.shape[:-2], x.shape[-2]
    if W is None:
        W = jnp.broadcast_to(jnp.eye(2, dtype=dtype), batch + (n, 2, 2))
    W = jnp.asarray(W, dtype)
    mask = jnp.ones(batch + (n,), bool) if mask is None else jnp.asarray(mask)
    damping = jnp.asarray(damping, dtype)

    b = int(np.prod(batch)) if batch else 1
    flat = lambda a, tail: a.reshape((b,) + tail)
    res = _batched(
        flat(x, (n, 2)),
        flat(R, (n, 3, 3)),
        flat(t, (n, 3)),
        flat(W, (n, 2, 2)),
        flat(mask, (n,)),
        damping,
        int(iterations),
        adjoint,
        bool(dlt_gradient),
        linear_solver,
    )
    return jax.tree.map(lambda a: a.reshape(batch + a.shape[1:]), res)


def triangulate(
    x: Float[ArrayLike, "*batch views 2"],
    R: Float[ArrayLike, "*batch views 3 3"],
    t: Float[ArrayLike, "*batch views 3"],
    W: Float[ArrayLike, "*batch views 2 2"] | None = None,
    mask: Bool[ArrayLike, "*batch views"] | None = None,
    *,
    iterations: int = 2,
    damping: float | Float[ArrayLike, ""] = 0.1,
    adjoint: Adjoint = "unrolled",
    dlt_gradient: bool = False,
    linear_solver: lx.AbstractLinearSolver = lx.QR(),
) -> Float[Array, "*batch 3"]:
    """The refined point ``P*`` ``(..., 3)``; arguments as :func:`triangulate_result`.

    Under ``jit`` the unused diagnostics are dead code and cost nothing.
    """
    return triangulate_result(
        x,
        R,
        t,
        W,
        mask,
        iterations=iterations,
        damping=damping,
        adjoint=adjoint,
        dlt_gradient=dlt_gradient,
        linear_solver=linear_solver,
    ).point


def triangulation_loss(
    x: Float[ArrayLike, "*batch views 2"],
    P: Float[ArrayLike, "*batch 3"],
    R: Float[ArrayLike, "*batch views 3 3"],
    t: Float[ArrayLike, "*batch views 3"],
    mask: Bool[ArrayLike, "*batch views"] | None = None,
) -> Float[Array, "*batch"]:
    """Paper's ``L_tri``: mean over unmasked views of ``||x_j - Pi_j(P)||_1`` (normalised coords).

    A view where ``P`` is behind the camera (depth below ``MIN_DEPTH``) projects with the depth
    clamped to ``MIN_DEPTH``: the loss stays finite and large, and its gradient finite.  With no
    unmasked view the loss is 0.
    """
    x = jnp.asarray(x)
    mask = jnp.ones(x.shape[:-1], bool) if mask is None else jnp.asarray(mask)
    Xc = jnp.einsum("...nij,...j->...ni", R, P) + t
    z = jnp.maximum(Xc[..., 2], MIN_DEPTH)
    proj = Xc[..., :2] / z[..., None]
    err = jnp.sum(jnp.abs(jnp.where(mask[..., None], x - proj, 0.0)), axis=-1)
    count = jnp.sum(mask, axis=-1)
    return jnp.sum(err, axis=-1) / jnp.maximum(count, 1).astype(err.dtype)
