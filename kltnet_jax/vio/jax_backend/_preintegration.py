"""On-manifold IMU preintegration (Forster et al., "On-Manifold Preintegration for Real-Time
Visual-Inertial Odometry", T-RO 2017) in JAX, differentiable, in float64 where it is enabled.

The preintegrated motion between keyframes ``i`` and ``j`` is kept as one tangent vector
``xi = (theta, p, v)`` in the frame of ``i``: ``Delta R = Exp(theta)``, ``Delta p = p``,
``Delta v = v``.  Each measurement ``(a, w, dt)``, corrected by the bias estimate, moves it by

    theta+ = theta + Jr(theta)^-1 w dt
    p+     = p + v dt + Exp(theta) a dt^2 / 2
    v+     = v + Exp(theta) a dt

(``Jr`` the right Jacobian of SO(3)): the tangent-space discretisation that GTSAM's
``PreintegratedCombinedMeasurements`` integrates in its default build, so both give the same
numbers for the same pieces (``kltnet_jax.vio._imu.integration_pieces``).  The bias Jacobians
``d xi / d (b_a, b_g)`` are the exact derivatives of that recursion (forward-mode through each
step), which is what first-order bias correction needs; the covariance of the combined factor's
residual ``(xi, b_j - b_i)`` is propagated with the same step Jacobians and the continuous-time
noise densities (each divided or multiplied by the piece's ``dt``, as GTSAM discretises them).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import jaxlie
from jaxtyping import Array, ArrayLike, Float


@dataclasses.dataclass(frozen=True)
class PreintegrationNoise:
    """Continuous-time densities (EuRoC ``sensor.yaml`` meaning; :class:`kltnet_jax.vio.ImuNoise`)
    and the integration noise on position, as GTSAM's ``PreintegrationCombinedParams`` takes them."""

    gyro_noise_density: float
    accel_noise_density: float
    gyro_random_walk: float
    accel_random_walk: float
    integration_sigma: float = 1e-4

    @classmethod
    def from_imu_noise(cls, noise, integration_sigma: float = 1e-4) -> PreintegrationNoise:
        return cls(
            noise.gyro_noise_density,
            noise.accel_noise_density,
            noise.gyro_random_walk,
            noise.accel_random_walk,
            integration_sigma,
        )


class Preintegrated(NamedTuple):
    """Preintegrated IMU motion from keyframe ``i`` to ``j``, linearised at ``bias_hat``."""

    dt: Float[Array, ""]
    """Integrated time, s."""
    xi: Float[Array, "9"]
    """``(theta, p, v)``: ``Delta R = Exp(theta)``, ``Delta p``, ``Delta v`` in the frame of ``i``."""
    H_bias: Float[Array, "9 6"]
    """``d xi / d (b_a, b_g)`` at ``bias_hat``."""
    bias_hat: Float[Array, "6"]
    """The biases ``(b_a, b_g)`` the measurements were corrected with."""
    cov: Float[Array, "15 15"]
    """Covariance of the combined IMU factor's residual ``(theta, p, v, b_a, b_g)`` (GTSAM's
    ``preintMeasCov``, same order)."""


def skew(v: Float[ArrayLike, "3"]) -> Float[Array, "3 3"]:
    v = jnp.asarray(v)
    z = jnp.zeros((), v.dtype)
    return jnp.stack(
        [jnp.stack([z, -v[2], v[1]]), jnp.stack([v[2], z, -v[0]]), jnp.stack([-v[1], v[0], z])],
    )


def right_jacobian_inverse(theta: Float[ArrayLike, "3"]) -> Float[Array, "3 3"]:
    """``Jr(theta)^-1 = I + [theta]x / 2 + (1 / |theta|^2 - (1 + cos|theta|) / (2 |theta| sin|theta|)) [theta]x^2``,
    by its Taylor series (``1/12 + |theta|^2 / 720``) near zero, with finite derivatives there."""
    theta = jnp.asarray(theta)
    t2 = jnp.sum(theta * theta)
    small = t2 < 1e-8
    t2s = jnp.where(small, 1.0, t2)
    t = jnp.sqrt(t2s)
    c = jnp.where(small, 1.0 / 12.0 + t2 / 720.0, 1.0 / t2s - (1.0 + jnp.cos(t)) / (2.0 * t * jnp.sin(t)))
    K = skew(theta)
    return jnp.eye(3, dtype=theta.dtype) + 0.5 * K + c * (K @ K)


def _step(xi: Float[Array, "9"], a: Float[Array, "3"], w: Float[Array, "3"], dt) -> Float[Array, "9"]:
    theta, p, v = xi[:3], xi[3:6], xi[6:]
    R = jaxlie.SO3.exp(theta).as_matrix()
    a_nav = R @ a
    return jnp.concatenate(
        [theta + right_jacobian_inverse(theta) @ w * dt, p + v * dt + 0.5 * dt * dt * a_nav, v + a_nav * dt]
    )


def preintegrate(
    accel: Float[ArrayLike, "n 3"],
    gyro: Float[ArrayLike, "n 3"],
    dt: Float[ArrayLike, " n"],
    bias_hat: Float[ArrayLike, "6"],
    noise: PreintegrationNoise,
) -> Preintegrated:
    """Integrate ``n`` measurements (pieces with ``dt <= 0`` are skipped, so one compiled program
    serves padded intervals), corrected by ``bias_hat = (b_a, b_g)``."""
    accel, gyro, dt, bias_hat = (jnp.asarray(x) for x in (accel, gyro, dt, bias_hat))
    dtype = accel.dtype
    eye3 = jnp.eye(3, dtype=dtype)
    acc_cov, gyr_cov = noise.accel_noise_density**2 * eye3, noise.gyro_noise_density**2 * eye3
    int_cov = noise.integration_sigma**2 * eye3
    ba_cov, bg_cov = noise.accel_random_walk**2 * eye3, noise.gyro_random_walk**2 * eye3

    def body(carry, m):
        T, xi, H, cov = carry
        a, w, d = m
        use = d > 0
        d_safe = jnp.where(use, d, 1.0)
        a_c, w_c = a - bias_hat[:3], w - bias_hat[3:]
        nxt = _step(xi, a_c, w_c, d)
        A, B, C = jax.jacfwd(_step, argnums=(0, 1, 2))(xi, a_c, w_c, d)
        # The biases enter as -b: d xi+ / d b = A d xi / d b - (B, C).
        H_next = A @ H - jnp.concatenate([B, C], axis=1)
        # Covariance of the factor's residual (xi error, b_j - b_i): the biases drift during the
        # interval, and a drift shows in the measurements with the sign of the measurement (+B, +C),
        # unlike a change of the linearisation point bias_hat (-B, -C, as in H_bias).
        F = jnp.zeros((15, 15), dtype)
        F = F.at[:9, :9].set(A).at[:9, 9:12].set(B).at[:9, 12:].set(C).at[9:, 9:].set(jnp.eye(6, dtype=dtype))
        Q = jnp.zeros((15, 15), dtype)
        Q = Q.at[:9, :9].set(B @ acc_cov @ B.T / d_safe + C @ gyr_cov @ C.T / d_safe)
        Q = Q.at[3:6, 3:6].add(int_cov * d).at[9:12, 9:12].set(ba_cov * d).at[12:, 12:].set(bg_cov * d)
        cov_next = F @ cov @ F.T + Q
        keep = lambda new, old: jnp.where(use, new, old)  # noqa: E731
        return (keep(T + d, T), keep(nxt, xi), keep(H_next, H), keep(cov_next, cov)), None

    init = (jnp.zeros((), dtype), jnp.zeros(9, dtype), jnp.zeros((9, 6), dtype), jnp.zeros((15, 15), dtype))
    (T, xi, H, cov), _ = jax.lax.scan(body, init, (accel, gyro, dt))
    return Preintegrated(T, xi, H, bias_hat, cov)


def bias_corrected(pim: Preintegrated, bias: Float[ArrayLike, "6"]) -> Float[Array, "9"]:
    """``xi`` at another bias, to first order: ``xi + H_bias (bias - bias_hat)``."""
    return pim.xi + pim.H_bias @ (jnp.asarray(bias) - pim.bias_hat)


def predict(
    pim: Preintegrated,
    R_i: Float[ArrayLike, "3 3"],
    p_i: Float[ArrayLike, "3"],
    v_i: Float[ArrayLike, "3"],
    bias: Float[ArrayLike, "6"],
    gravity: Float[ArrayLike, "3"],
) -> tuple[Float[Array, "3 3"], Float[Array, "3"], Float[Array, "3"]]:
    """The state at ``j`` from the state at ``i`` (world-from-body rotation, position, velocity)
    and the preintegrated motion at ``bias``; ``gravity`` is the world's (e.g. ``(0, 0, -9.81)``)."""
    R_i, p_i, v_i, g = (jnp.asarray(x) for x in (R_i, p_i, v_i, gravity))
    xi = bias_corrected(pim, bias)
    T = pim.dt
    R_j = R_i @ jaxlie.SO3.exp(xi[:3]).as_matrix()
    p_j = p_i + v_i * T + 0.5 * T * T * g + R_i @ xi[3:6]
    v_j = v_i + g * T + R_i @ xi[6:]
    return R_j, p_j, v_j
