"""The residuals of the GTSAM back end's factors, in JAX, with GTSAM's conventions, so one window
has the same cost in both (``tests/vio/test_jax_factors.py`` compares every factor's error).

Conventions (GTSAM 4.3): tangent vectors list rotation first (``Pose3``: ``(omega, rho)``;
``NavState``: ``(omega, rho_p, rho_v)``), and a factor's error is the group logarithm of
``measured^-1 * estimate`` (priors) or ``state_j^-1 * predicted_j`` (the combined IMU factor);
biases are ``(b_a, b_g)``.  A Gaussian factor costs ``|e|^2_Sigma / 2``; a robust one
``rho(|e|_Sigma)`` with GTSAM's Huber or Cauchy ``rho``.
"""

from __future__ import annotations

from typing import Literal

import jax
import jax.numpy as jnp
import jaxlie
from jaxtyping import Array, ArrayLike, Float

from ._preintegration import Preintegrated, bias_corrected, right_jacobian_inverse


def left_jacobian_inverse(omega: Float[ArrayLike, "3"]) -> Float[Array, "3 3"]:
    """``Jl(omega)^-1``, the ``V^-1`` of the SE(3) logarithm: ``Jl(omega) = Jr(-omega)``."""
    return right_jacobian_inverse(-jnp.asarray(omega))


def so3_log(R: Float[ArrayLike, "3 3"]) -> Float[Array, "3"]:
    return jaxlie.SO3.from_matrix(jnp.asarray(R)).log()


def pose_log(R: Float[ArrayLike, "3 3"], t: Float[ArrayLike, "3"]) -> Float[Array, "6"]:
    """``Pose3::Logmap``: ``(omega, Jl(omega)^-1 t)``."""
    w = so3_log(R)
    return jnp.concatenate([w, left_jacobian_inverse(w) @ jnp.asarray(t)])


def navstate_log(R, p, v) -> Float[Array, "9"]:
    """``NavState::Logmap`` (the SE_2(3) logarithm): ``(omega, Jl^-1 p, Jl^-1 v)``."""
    w = so3_log(R)
    Vi = left_jacobian_inverse(w)
    return jnp.concatenate([w, Vi @ jnp.asarray(p), Vi @ jnp.asarray(v)])


def pose_prior_error(R, t, R_prior, t_prior) -> Float[Array, "6"]:
    """``PriorFactorPose3``: ``Logmap(prior^-1 * pose)``."""
    R, t, R_prior, t_prior = (jnp.asarray(x) for x in (R, t, R_prior, t_prior))
    return pose_log(R_prior.T @ R, R_prior.T @ (t - t_prior))


def imu_error(
    pim: Preintegrated,
    R_i,
    p_i,
    v_i,
    b_i,
    R_j,
    p_j,
    v_j,
    b_j,
    gravity: Float[ArrayLike, "3"],
) -> Float[Array, "15"]:
    """``CombinedImuFactor``: ``(NavState::Logmap(state_j^-1 * predicted_j), b_i - b_j)``, the
    prediction from state ``i`` at bias ``b_i`` (first-order bias correction)."""
    R_i, p_i, v_i, b_i, R_j, p_j, v_j, b_j, g = (
        jnp.asarray(x) for x in (R_i, p_i, v_i, b_i, R_j, p_j, v_j, b_j, gravity)
    )
    xi = bias_corrected(pim, b_i)
    T = pim.dt
    R_pred = R_i @ jaxlie.SO3.exp(xi[:3]).as_matrix()
    p_pred = p_i + v_i * T + 0.5 * T * T * g + R_i @ xi[3:6]
    v_pred = v_i + g * T + R_i @ xi[6:]
    nav = navstate_log(R_j.T @ R_pred, R_j.T @ (p_pred - p_j), R_j.T @ (v_pred - v_j))
    return jnp.concatenate([nav, b_i - b_j])


def imu_factor_covariance(pim: Preintegrated) -> Float[Array, "15 15"]:
    """The covariance of :func:`imu_error`: ``pim.cov`` (of ``(theta, p, v, b_j - b_i)``) carried to
    the factor's chart, the NavState coordinates at the preintegrated motion ``Delta``
    (``Logmap(Delta^-1 * Delta(xi'))`` for a perturbed ``xi'``), with the bias residual's sign
    (``b_i - b_j``): what ``CombinedImuFactor`` whitens with."""
    xi0 = jax.lax.stop_gradient(pim.xi)
    R0 = jaxlie.SO3.exp(xi0[:3]).as_matrix()

    def chart(x):
        R = jaxlie.SO3.exp(x[:3]).as_matrix()
        return navstate_log(R0.T @ R, R0.T @ (x[3:6] - xi0[3:6]), R0.T @ (x[6:] - xi0[6:]))

    J = jax.jacfwd(chart)(xi0)
    T = jnp.zeros((15, 15), J.dtype).at[:9, :9].set(J).at[9:, 9:].set(-jnp.eye(6, dtype=J.dtype))
    return T @ pim.cov @ T.T


def projection_error(
    R_world_body,
    t_world_body,
    R_body_cam,
    t_body_cam,
    K: Float[ArrayLike, "5"],
    point: Float[ArrayLike, "3"],
    measured: Float[ArrayLike, "2"],
) -> Float[Array, "2"]:
    """``GenericProjectionFactorCal3_S2`` with ``body_P_sensor``: the pinhole projection of
    ``point`` (world) by the camera ``T_world_body @ T_body_cam``, less ``measured`` (px).
    ``K = (fx, fy, skew, cx, cy)``, Cal3_S2's order."""
    R_wb, t_wb, R_bc, t_bc, K, X, z = (
        jnp.asarray(x) for x in (R_world_body, t_world_body, R_body_cam, t_body_cam, K, point, measured)
    )
    R_wc = R_wb @ R_bc
    t_wc = R_wb @ t_bc + t_wb
    Xc = R_wc.T @ (X - t_wc)
    x, y = Xc[0] / Xc[2], Xc[1] / Xc[2]
    fx, fy, s, cx, cy = K[0], K[1], K[2], K[3], K[4]
    return jnp.stack([fx * x + s * y + cx, fy * y + cy]) - z


Kernel = Literal["none", "huber", "cauchy"]


def robust_loss(squared: Float[ArrayLike, "*b"], kernel: Kernel, k: float) -> Float[Array, "*b"]:
    """GTSAM's factor error from a squared Mahalanobis distance ``d^2``: ``d^2 / 2`` (Gaussian),
    Huber ``d^2 / 2`` inside ``k`` and ``k d - k^2 / 2`` outside, Cauchy ``k^2 / 2 log(1 + d^2 / k^2)``."""
    sq = jnp.asarray(squared)
    if kernel == "none":
        return 0.5 * sq
    if kernel == "huber":
        d = jnp.sqrt(jnp.where(sq > 0, sq, 1.0))
        return jnp.where(sq <= k * k, 0.5 * sq, k * d - 0.5 * k * k)
    if kernel == "cauchy":
        return 0.5 * k * k * jnp.log1p(sq / (k * k))
    raise ValueError(f"robust_loss: unknown kernel {kernel!r}; choose 'none', 'huber' or 'cauchy'")


def mahalanobis_sq(e: Float[ArrayLike, "*b n"], information: Float[ArrayLike, "*b n n"]) -> Float[Array, "*b"]:
    e, info = jnp.asarray(e), jnp.asarray(information)
    return jnp.einsum("...i,...ij,...j->...", e, info, e)
