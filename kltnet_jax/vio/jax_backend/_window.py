"""One sliding window of the visual-inertial estimator, solved in JAX: the GTSAM back end's
factors (``_factors``) over ``K`` keyframe states and ``L`` landmarks, minimised by
Levenberg-Marquardt with the landmarks eliminated by the Schur complement.

Static shapes: a window holds ``K`` states, ``K - 1`` IMU factors, up to ``L`` landmarks and ``M``
observations, each slot with a mask, so one compiled program solves every window of that size
whatever its content.

The Levenberg-Marquardt loop is written here, not taken from optimistix: optimistix's solvers
see a flat residual vector, and the structure that makes a window cheap (each landmark couples
to the states only through its own 3x3 block) is not something its linear solves can use.  The
reduced system on the states is solved with lineax (Cholesky).  Robust factors enter each
Gauss-Newton step reweighted (``w = rho'(d) / d``, GTSAM's own treatment), and steps are accepted
on the robust cost itself, so the optimum is the stationary point of GTSAM's graph error.

State tangent (15 per keyframe): ``(dtheta, dp, dv, db_a, db_g)`` with ``R <- R Exp(dtheta)``,
``p <- p + R dp``; landmarks move in world coordinates.  The chart does not change the optimum.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import jaxlie
import lineax as lx
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ._factors import (
    Kernel,
    imu_error,
    imu_factor_covariance,
    mahalanobis_sq,
    pose_prior_error,
    projection_error,
    robust_loss,
)
from ._preintegration import Preintegrated


class WindowStates(NamedTuple):
    """Keyframe states: world-from-body rotation, position, world velocity, biases ``(b_a, b_g)``."""

    R: Float[Array, "K 3 3"]
    p: Float[Array, "K 3"]
    v: Float[Array, "K 3"]
    b: Float[Array, "K 6"]


class WindowProblem(NamedTuple):
    """A window's factors and initial values (every array has a static shape; masks say which
    slots are real)."""

    states: WindowStates
    """Initial values."""
    landmarks: Float[Array, "L 3"]
    """Initial landmark positions (world)."""
    landmark_mask: Bool[Array, " L"]
    pims: Preintegrated
    """IMU factor ``k`` joins states ``k`` and ``k + 1`` (fields with a leading ``K - 1`` axis)."""
    prior_R: Float[Array, "3 3"]
    prior_p: Float[Array, "3"]
    prior_pose_information: Float[Array, "6 6"]
    """Pose prior on state 0, GTSAM's tangent order (rotation, translation)."""
    prior_v: Float[Array, "3"]
    prior_v_information: Float[Array, "3 3"]
    prior_b: Float[Array, "6"]
    prior_b_information: Float[Array, "6 6"]
    landmark_prior: Float[Array, "L 3"]
    landmark_prior_information: Float[Array, "L 3 3"]
    obs_keyframe: Int[Array, " M"]
    obs_landmark: Int[Array, " M"]
    obs_px: Float[Array, "M 2"]
    obs_information: Float[Array, "M 2 2"]
    """Each observation's W in pixels (the back end's ``FrameObservations.information``)."""
    obs_kernel_k: Float[Array, " M"]
    """The robust kernel's threshold per observation, whitened units."""
    obs_mask: Bool[Array, " M"]
    R_body_cam: Float[Array, "3 3"]
    t_body_cam: Float[Array, "3"]
    K: Float[Array, "5"]
    """``(fx, fy, skew, cx, cy)``."""
    gravity: Float[Array, "3"]
    state_mask: Bool[Array, " K"] | None = None
    """Which state slots are real (None: all).  An empty slot is pinned: a window that is not yet
    full is solved by the same program as a full one."""
    imu_mask: Bool[Array, " Km1"] | None = None
    """Which IMU factors are real (None: all)."""
    prior_coupling: Float[Array, "15 15"] | None = None
    """Off-diagonal information of the prior on state 0, added to the three diagonal blocks
    above; None: none."""
    marginal: LinearPrior | None = None
    """What earlier windows left of the states and landmarks they marginalised (None: nothing)."""


class LinearPrior(NamedTuple):
    """A Gaussian on the window's states, linearised at ``at``: the cost
    ``0.5 dx^T information dx + gradient^T dx`` with ``dx`` each state's tangent from ``at`` (the
    solver's chart), as GTSAM's ``LinearContainerFactor`` holds a marginal."""

    at: WindowStates
    information: Float[Array, "15K 15K"]
    gradient: Float[Array, " 15K"]


@dataclasses.dataclass(frozen=True)
class WindowSolverConfig:
    """Levenberg-Marquardt settings (GTSAM's defaults where it has one)."""

    kernel: Kernel = "cauchy"
    max_iterations: int = 100
    lambda_initial: float = 1e-5
    lambda_factor: float = 10.0
    lambda_max: float = 1e10
    relative_tolerance: float = 1e-12
    """Stop when an accepted step lowers the cost by less than this fraction."""
    absolute_tolerance: float = 0.0
    """... or by less than this much (GTSAM's ``absoluteErrorTol``)."""

    def max_trials(self) -> int:
        """Steps tried at most, accepted or not: each rejection multiplies lambda by the factor,
        each acceptance divides it, and lambda stays below ``lambda_max``."""
        span = math.log(self.lambda_max / self.lambda_initial) / math.log(self.lambda_factor)
        return 2 * self.max_iterations + max(int(math.ceil(span)), 0) + 1


class WindowSolution(NamedTuple):
    states: WindowStates
    landmarks: Float[Array, "L 3"]
    cost: Float[Array, ""]
    """GTSAM's graph error at the answer."""
    initial_cost: Float[Array, ""]
    iterations: Int[Array, ""]
    """Accepted steps (GTSAM's count: a rejected step is part of the iteration that follows)."""
    converged: Bool[Array, ""]


def _retract(states: WindowStates, d: Float[Array, "K 15"]) -> WindowStates:
    R = states.R @ jax.vmap(lambda w: jaxlie.SO3.exp(w).as_matrix())(d[:, :3])
    p = states.p + jnp.einsum("kij,kj->ki", states.R, d[:, 3:6])
    return WindowStates(R, p, states.v + d[:, 6:9], states.b + d[:, 9:])


def _local(states: WindowStates, at: WindowStates) -> Float[Array, "K 15"]:
    """The tangent that :func:`_retract` takes ``at`` to ``states`` along (per state)."""
    dR = jnp.einsum("kji,kjl->kil", at.R, states.R)
    dtheta = jax.vmap(lambda r: jaxlie.SO3.from_matrix(r).log())(dR)
    dp = jnp.einsum("kji,kj->ki", at.R, states.p - at.p)
    return jnp.concatenate([dtheta, dp, states.v - at.v, states.b - at.b], axis=1)


def _marginal_terms(marginal: LinearPrior, states: WindowStates):
    """The linear prior's cost, and its gradient and Gauss-Newton Hessian in the chart at ``states``."""
    K = states.p.shape[0]
    dx = _local(states, marginal.at)
    J = jax.vmap(lambda k: jax.jacfwd(lambda d: _local_one(states, marginal.at, k, d))(jnp.zeros(15, dx.dtype)))(
        jnp.arange(K)
    )
    flat = dx.reshape(-1)
    cost = 0.5 * flat @ marginal.information @ flat + marginal.gradient @ flat
    Hb = marginal.information.reshape(K, 15, K, 15)
    H = jnp.einsum("kai,kamb,mbj->kmij", J, Hb, J)
    g = jnp.einsum("kai,ka->ki", J, (marginal.information @ flat + marginal.gradient).reshape(K, 15))
    return cost, H, g


def _local_one(states: WindowStates, at: WindowStates, k, d):
    R, p, v, b = _one(states, k, d)
    dR = at.R[k].T @ R
    return jnp.concatenate([jaxlie.SO3.from_matrix(dR).log(), at.R[k].T @ (p - at.p[k]), v - at.v[k], b - at.b[k]])


def _one(states: WindowStates, k, d: Float[Array, "15"]):
    """State ``k`` moved by ``d`` (for per-factor Jacobians at ``d = 0``)."""
    R = states.R[k] @ jaxlie.SO3.exp(d[:3]).as_matrix()
    return R, states.p[k] + states.R[k] @ d[3:6], states.v[k] + d[6:9], states.b[k] + d[9:]


def _imu_infos(problem: WindowProblem) -> Float[Array, "Km1 15 15"]:
    cov = jax.vmap(imu_factor_covariance)(problem.pims)
    return jnp.linalg.inv(cov)


def _factor_terms(problem: WindowProblem, states: WindowStates, landmarks, kernel: Kernel):
    """Per-factor errors, Jacobians at the current values, information and robust weights."""
    K = states.R.shape[0]
    z15 = jnp.zeros(15, states.p.dtype)
    z3 = jnp.zeros(3, states.p.dtype)
    g = problem.gravity

    def imu_res(di, dj, k):
        pim = jax.tree.map(lambda a: a[k], problem.pims)
        return imu_error(pim, *_one(states, k, di), *_one(states, k + 1, dj), g)

    ks = jnp.arange(K - 1)
    e_imu = jax.vmap(lambda k: imu_res(z15, z15, k))(ks)
    Ji, Jj = jax.vmap(lambda k: jax.jacfwd(imu_res, argnums=(0, 1))(z15, z15, k))(ks)

    def prior_res(d):
        R, p, v, b = _one(states, 0, d)
        return jnp.concatenate(
            [pose_prior_error(R, p, problem.prior_R, problem.prior_p), v - problem.prior_v, b - problem.prior_b]
        )

    e_prior = prior_res(z15)
    J_prior = jax.jacfwd(prior_res)(z15)

    def proj_res(ds, dl, k, l, px):
        R, p, _, _ = _one(states, k, ds)
        return projection_error(R, p, problem.R_body_cam, problem.t_body_cam, problem.K, landmarks[l] + dl, px)

    args = (problem.obs_keyframe, problem.obs_landmark, problem.obs_px)
    e_obs = jax.vmap(lambda k, l, px: proj_res(z15, z3, k, l, px))(*args)
    Js, Jl = jax.vmap(lambda k, l, px: jax.jacfwd(proj_res, argnums=(0, 1))(z15, z3, k, l, px))(*args)
    d2 = mahalanobis_sq(e_obs, problem.obs_information)
    return e_imu, Ji, Jj, e_prior, J_prior, e_obs, Js, Jl, d2


def _prior_information(problem: WindowProblem) -> Float[Array, "15 15"]:
    info = jnp.zeros((15, 15), problem.prior_p.dtype)
    info = info.at[:6, :6].set(problem.prior_pose_information)
    info = info.at[6:9, 6:9].set(problem.prior_v_information)
    info = info.at[9:, 9:].set(problem.prior_b_information)
    return info if problem.prior_coupling is None else info + problem.prior_coupling


def _imu_mask(problem: WindowProblem) -> Bool[Array, " Km1"]:
    n = problem.pims.dt.shape[0]
    return jnp.ones(n, bool) if problem.imu_mask is None else problem.imu_mask


def _state_mask(problem: WindowProblem) -> Bool[Array, " K"]:
    n = problem.states.p.shape[0]
    return jnp.ones(n, bool) if problem.state_mask is None else problem.state_mask


def window_cost(
    problem: WindowProblem, states: WindowStates, landmarks: Float[Array, "L 3"], kernel: Kernel
) -> Float[Array, ""]:
    """GTSAM's graph error of the window at these values (masked slots excluded)."""
    e_imu, _, _, e_prior, _, e_obs, _, _, d2 = _factor_terms(problem, states, landmarks, kernel)
    cost = robust_loss(mahalanobis_sq(e_prior, _prior_information(problem)), "none", 0.0)
    imu = robust_loss(mahalanobis_sq(e_imu, _imu_infos(problem)), "none", 0.0)
    cost = cost + jnp.sum(jnp.where(_imu_mask(problem), imu, 0.0))
    per_obs = jax.vmap(lambda s, k: robust_loss(s, kernel, k))(d2, problem.obs_kernel_k)
    cost = cost + jnp.sum(jnp.where(problem.obs_mask, per_obs, 0.0))
    dl = landmarks - problem.landmark_prior
    lm = robust_loss(mahalanobis_sq(dl, problem.landmark_prior_information), "none", 0.0)
    cost = cost + jnp.sum(jnp.where(problem.landmark_mask, lm, 0.0))
    if problem.marginal is not None:
        cost = cost + _marginal_terms(problem.marginal, states)[0]
    return cost


def _robust_weight(d2, kernel: Kernel, k):
    """``rho'(d) / d``: the IRLS weight of GTSAM's robust noise models."""
    if kernel == "none":
        return jnp.ones_like(d2)
    if kernel == "huber":
        d = jnp.sqrt(jnp.where(d2 > 0, d2, 1.0))
        return jnp.where(d2 <= k * k, 1.0, k / d)
    return 1.0 / (1.0 + d2 / (k * k))


def _normal_equations(problem: WindowProblem, states, landmarks, kernel: Kernel):
    K, L = states.R.shape[0], landmarks.shape[0]
    dtype = states.p.dtype
    e_imu, Ji, Jj, e_prior, J_prior, e_obs, Js, Jl, d2 = _factor_terms(problem, states, landmarks, kernel)
    Hss = jnp.zeros((K, K, 15, 15), dtype)
    gs = jnp.zeros((K, 15), dtype)
    # Prior on state 0.
    P = _prior_information(problem)
    Hss = Hss.at[0, 0].add(J_prior.T @ P @ J_prior)
    gs = gs.at[0].add(J_prior.T @ P @ e_prior)
    # IMU factors.
    Li = jnp.where(_imu_mask(problem)[:, None, None], _imu_infos(problem), 0.0)
    i, j = jnp.arange(K - 1), jnp.arange(1, K)
    t = lambda A, B: jnp.einsum("nri,nrs,nsj->nij", A, Li, B)  # noqa: E731
    Hss = Hss.at[i, i].add(t(Ji, Ji)).at[i, j].add(t(Ji, Jj)).at[j, i].add(t(Jj, Ji)).at[j, j].add(t(Jj, Jj))
    gs = (
        gs.at[i].add(jnp.einsum("nri,nrs,ns->ni", Ji, Li, e_imu)).at[j].add(jnp.einsum("nri,nrs,ns->ni", Jj, Li, e_imu))
    )
    # Observations, reweighted by the kernel (and zero where masked).
    w = jnp.where(problem.obs_mask, _robust_weight(d2, kernel, problem.obs_kernel_k), 0.0)
    Wo = w[:, None, None] * problem.obs_information
    k, l = problem.obs_keyframe, problem.obs_landmark
    Hss = Hss.at[k, k].add(jnp.einsum("mri,mrs,msj->mij", Js, Wo, Js))
    gs = gs.at[k].add(jnp.einsum("mri,mrs,ms->mi", Js, Wo, e_obs))
    Hsl = jnp.zeros((K, L, 15, 3), dtype).at[k, l].add(jnp.einsum("mri,mrs,msj->mij", Js, Wo, Jl))
    Hll = jnp.zeros((L, 3, 3), dtype).at[l].add(jnp.einsum("mri,mrs,msj->mij", Jl, Wo, Jl))
    gl = jnp.zeros((L, 3), dtype).at[l].add(jnp.einsum("mri,mrs,ms->mi", Jl, Wo, e_obs))
    # Landmark priors (Jacobian I).
    lm = problem.landmark_mask[:, None, None]
    Hll = Hll + jnp.where(lm, problem.landmark_prior_information, 0.0)
    gl = gl + jnp.where(
        problem.landmark_mask[:, None],
        jnp.einsum("lij,lj->li", problem.landmark_prior_information, landmarks - problem.landmark_prior),
        0.0,
    )
    if problem.marginal is not None:
        _, Hm, gm = _marginal_terms(problem.marginal, states)
        Hss, gs = Hss + Hm, gs + gm
    # Empty state slots: an identity block and no gradient, so their step is exactly zero.
    sm = _state_mask(problem)
    pair = sm[:, None] & sm[None, :]
    eye = jnp.broadcast_to(jnp.eye(15, dtype=dtype), (K, 15, 15))
    Hss = jnp.where(pair[:, :, None, None], Hss, 0.0)
    Hss = Hss.at[jnp.arange(K), jnp.arange(K)].set(jnp.where(sm[:, None, None], Hss[jnp.arange(K), jnp.arange(K)], eye))
    gs = jnp.where(sm[:, None], gs, 0.0)
    Hsl = jnp.where(sm[:, None, None, None], Hsl, 0.0)
    return Hss, gs, Hsl, Hll, gl


def _damped_step(Hss, gs, Hsl, Hll, gl, lam, landmark_mask):
    """The LM step ``(H + lam I) d = -g`` with the landmarks eliminated (Schur complement)."""
    K, L = Hsl.shape[:2]
    dtype = Hss.dtype
    eye3 = jnp.broadcast_to(jnp.eye(3, dtype=dtype), Hll.shape)
    # Empty landmark slots get an identity block: their step is then exactly zero.
    Hll = jnp.where(landmark_mask[:, None, None], Hll + lam * eye3, eye3)
    Hll_inv = jnp.linalg.inv(Hll)
    S = Hss - jnp.einsum("klab,lbc,mldc->kmad", Hsl, Hll_inv, Hsl)
    S = jnp.swapaxes(S, 1, 2).reshape(15 * K, 15 * K) + lam * jnp.eye(15 * K, dtype=dtype)
    rhs = -(gs - jnp.einsum("klab,lbc,lc->ka", Hsl, Hll_inv, gl)).reshape(-1)
    S = 0.5 * (S + S.T)
    ds = lx.linear_solve(lx.MatrixLinearOperator(S, lx.positive_semidefinite_tag), rhs, lx.Cholesky()).value
    ds = ds.reshape(K, 15)
    dl = -jnp.einsum("lab,lb->la", Hll_inv, gl + jnp.einsum("klab,ka->lb", Hsl, ds))
    return ds, jnp.where(landmark_mask[:, None], dl, 0.0)


def solve_window(
    problem: WindowProblem,
    config: WindowSolverConfig = WindowSolverConfig(),
    adjoint: Literal["implicit", "unrolled"] | None = "implicit",
) -> WindowSolution:
    """Minimise the window's graph error from its initial values (jit it: shapes are static).

    Differentiable in every array of ``problem`` (the observations' W and pixels, the IMU, the
    priors), by ``adjoint``:

    - ``implicit``: the implicit function theorem at the answer, ``dx*/dtheta = -H^-1 d(grad)/dtheta``
      with the exact Hessian of the graph error in the solver's chart.  The derivative of the
      optimum itself, exact where the solver converged, at the cost of one dense ``(15 K + 3 L)``
      Hessian; it knows nothing of the path.  It sees a change of W only through where it moves the
      optimum: scaling every factor's information together moves nothing and has zero gradient,
      while scaling the visual W against the IMU (what a learned W does) is seen.
    - ``unrolled``: reverse mode through the Levenberg-Marquardt iterations (a scan of
      ``config.max_trials()`` steps; those after convergence change nothing).  The derivative of the
      program as run, path and all: for a solver stopped early it also says how W changes where
      the iterations got to.
    - ``None``: no derivative (a ``while_loop``, not reverse-differentiable): the estimator's
      per-keyframe solve, which skips the implicit adjoint's dense Hessian.
    """
    if adjoint is None:
        return _solve(problem, config, unrolled=False)
    if adjoint == "implicit":
        sol = _solve(jax.lax.stop_gradient(problem), config, unrolled=False)
        return _implicit_solution(problem, sol, config.kernel)
    if adjoint == "unrolled":
        return _solve(problem, config, unrolled=True)
    raise ValueError(f"solve_window: adjoint must be 'implicit' or 'unrolled', got {adjoint!r}")


def _implicit_solution(problem: WindowProblem, sol: WindowSolution, kernel: Kernel) -> WindowSolution:
    """``sol`` in value, with the implicit-function derivative of the optimum in ``problem``."""
    s_star = jax.lax.stop_gradient(sol.states)
    x_star = jax.lax.stop_gradient(sol.landmarks)
    K, L = s_star.R.shape[0], x_star.shape[0]
    n = 15 * K + 3 * L

    def cost_at(delta, prob):
        s = _retract(s_star, delta[: 15 * K].reshape(K, 15))
        return window_cost(prob, s, x_star + delta[15 * K :].reshape(L, 3), kernel)

    zero = jnp.zeros(n, x_star.dtype)
    grad = jax.grad(cost_at)
    H = jax.lax.stop_gradient(jax.hessian(cost_at)(zero, jax.lax.stop_gradient(problem)))
    # Empty landmark and state slots have no curvature: pin them.
    free = jnp.concatenate([jnp.repeat(_state_mask(problem), 15), jnp.repeat(problem.landmark_mask, 3)])
    H = jnp.where(free[:, None] & free[None, :], H, jnp.eye(n, dtype=H.dtype))
    g = grad(zero, problem)
    g = jnp.where(free, g - jax.lax.stop_gradient(g), 0.0)
    H = 0.5 * (H + H.T)
    delta = -lx.linear_solve(lx.MatrixLinearOperator(H, lx.symmetric_tag), g, lx.LU()).value
    states = _retract(s_star, delta[: 15 * K].reshape(K, 15))
    landmarks = x_star + delta[15 * K :].reshape(L, 3)
    return sol._replace(states=states, landmarks=landmarks)


def _solve(problem: WindowProblem, config: WindowSolverConfig, unrolled: bool) -> WindowSolution:
    kernel = config.kernel
    cost_of = lambda s, x: window_cost(problem, s, x, kernel)  # noqa: E731
    s0, x0 = problem.states, problem.landmarks
    c0 = cost_of(s0, x0)

    def cond(carry):
        _, _, _, lam, it, done = carry
        return (~done) & (it < config.max_iterations) & (lam < config.lambda_max)

    def body(carry):
        s, x, c, lam, it, _ = carry
        Hss, gs, Hsl, Hll, gl = _normal_equations(problem, s, x, kernel)
        ds, dl = _damped_step(Hss, gs, Hsl, Hll, gl, lam, problem.landmark_mask)
        s_new, x_new = _retract(s, ds), x + dl
        c_new = cost_of(s_new, x_new)
        ok = jnp.isfinite(c_new) & (c_new <= c)
        small = ok & ((c - c_new <= config.relative_tolerance * c) | (c - c_new < config.absolute_tolerance))
        pick = lambda a, b: jnp.where(ok, a, b)  # noqa: E731
        s = jax.tree.map(pick, s_new, s)
        return (
            s,
            pick(x_new, x),
            pick(c_new, c),
            jnp.where(ok, lam / config.lambda_factor, lam * config.lambda_factor),
            it + ok.astype(it.dtype),
            small,
        )

    lam0 = jnp.asarray(config.lambda_initial, c0.dtype)
    init = (s0, x0, c0, lam0, jnp.asarray(0), jnp.asarray(False))
    if unrolled:
        # A fixed-length scan (reverse mode needs one); finished iterations leave the carry as is.
        def scan_body(carry, _):
            nxt = body(carry)
            go = cond(carry)
            return jax.tree.map(lambda a, b: jnp.where(go, a, b), nxt, carry), None

        (s, x, c, lam, it, done), _ = jax.lax.scan(scan_body, init, None, length=config.max_trials())
    else:
        s, x, c, lam, it, done = jax.lax.while_loop(cond, body, init)
    return WindowSolution(s, x, c, c0, it, done)


class Marginalised(NamedTuple):
    """What the window keeps when its oldest state leaves (:func:`marginalise_oldest`)."""

    marginal: LinearPrior
    """The new prior on the states, already shifted: slot ``k`` holds what was slot ``k + 1``;
    the last slot is empty."""
    landmarks_out: Bool[Array, " L"]
    """The landmarks that left with the state (every landmark it saw)."""


def marginalise_oldest(
    problem: WindowProblem, states: WindowStates, landmarks: Float[Array, "L 3"], kernel: Kernel
) -> Marginalised:
    """Eliminate state 0, and every landmark it observes, from the window linearised at
    ``(states, landmarks)``: the factors that touch them (the priors on state 0, the marginal
    prior, the IMU factor to state 1, every observation and prior of those landmarks) become one
    Gaussian on the remaining states by the Schur complement, VINS-Mono's marginalisation of the
    oldest keyframe.  Nothing is dropped and nothing is counted twice: a track whose landmark
    left starts a new landmark from its later views."""
    K, L = states.p.shape[0], landmarks.shape[0]
    dtype = states.p.dtype
    seen0 = problem.obs_mask & (problem.obs_keyframe == 0)
    out = problem.landmark_mask & (jnp.zeros(L, bool).at[problem.obs_landmark].max(seen0))
    n_imu = problem.pims.dt.shape[0]
    sub = problem._replace(
        obs_mask=problem.obs_mask & out[problem.obs_landmark],
        landmark_mask=out,
        imu_mask=_imu_mask(problem) & (jnp.arange(n_imu) == 0),
    )
    Hss, gs, Hsl, Hll, gl = _normal_equations(sub, states, landmarks, kernel)
    eye3 = jnp.broadcast_to(jnp.eye(3, dtype=dtype), Hll.shape)
    Hll_inv = jnp.linalg.inv(jnp.where(out[:, None, None], Hll, eye3))
    S = Hss - jnp.einsum("klab,lbc,mldc->kmad", Hsl, Hll_inv, Hsl)
    S = jnp.swapaxes(S, 1, 2).reshape(15 * K, 15 * K)
    r = (gs - jnp.einsum("klab,lbc,lc->ka", Hsl, Hll_inv, gl)).reshape(-1)
    # Empty slots were pinned with an identity block: no information.
    real = jnp.repeat(_state_mask(problem), 15)
    S = jnp.where(real[:, None] & real[None, :], S, 0.0)
    r = jnp.where(real, r, 0.0)
    X = jnp.linalg.solve(S[:15, :15], jnp.concatenate([S[:15, 15:], r[:15, None]], axis=1))
    Hm = S[15:, 15:] - S[15:, :15] @ X[:, :-1]
    gm = r[15:] - S[15:, :15] @ X[:, -1]
    info = jnp.zeros((15 * K, 15 * K), dtype).at[: 15 * (K - 1), : 15 * (K - 1)].set(0.5 * (Hm + Hm.T))
    grad = jnp.zeros(15 * K, dtype).at[: 15 * (K - 1)].set(gm)
    shift = lambda a: jnp.concatenate([a[1:], a[-1:]], axis=0)  # noqa: E731
    at = jax.tree.map(shift, states)
    return Marginalised(LinearPrior(at, info, grad), out)


_LANDMARK_FIELDS = ("landmarks", "landmark_mask", "landmark_prior", "landmark_prior_information")
_OBSERVATION_FIELDS = ("obs_keyframe", "obs_landmark", "obs_px", "obs_information", "obs_kernel_k", "obs_mask")


def compact(problem: WindowProblem) -> WindowProblem:
    """The window without its empty landmark and observation slots (host side: the counts become
    the new static shapes).  The same optimum; the implicit adjoint's Hessian then spans the real
    unknowns only, which is what makes differentiating a window from the estimator cheap.  Real
    slots must come first, as the estimator writes them; ValueError otherwise."""
    out = {}
    for fields, mask in ((_LANDMARK_FIELDS, problem.landmark_mask), (_OBSERVATION_FIELDS, problem.obs_mask)):
        m = np.asarray(mask, bool)
        n = int(m.sum())
        if not m[:n].all():
            raise ValueError(f"compact: the real slots of {fields[0]} must come first, before the empty ones")
        out.update({f: getattr(problem, f)[:n] for f in fields})
    return problem._replace(**out)
