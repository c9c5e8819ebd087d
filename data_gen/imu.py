"""Simulated IMU samples: analytic truth from a C2 trajectory plus white noise and bias random walks.

Measurement model (per axis, in the IMU frame; world z-up, gravity ``g = (0, 0, -gravity)``)::

    gyro_k  = omega_imu(t_k)                         + b_g,k + n_g,k
    accel_k = R_world_imu(t_k)^T (a_world(t_k) - g)  + b_a,k + n_a,k

so an IMU at rest reads ``+gravity`` on its up axis.  White noise ``n ~ N(0, (density sqrt(rate))^2)``;
biases ``b_{k+1} = b_k + N(0, (walk / sqrt(rate))^2)`` start from ``N(0, bias_sigma^2)``.  These are
the discrete equivalents of the continuous-time densities Kalibr and EuRoC quote.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from jaxtyping import Float, Int

from .config import ImuConfig
from .spline import RigidSpline


@dataclasses.dataclass(frozen=True)
class ImuData:
    """IMU samples with their true biases (all float64 except the timestamps)."""

    t_ns: Int[np.ndarray, " N"]
    """Sample timestamps (int64 nanoseconds)."""
    gyro: Float[np.ndarray, "N 3"]
    """Measured angular velocity (rad/s, IMU frame)."""
    accel: Float[np.ndarray, "N 3"]
    """Measured specific force (m/s^2, IMU frame)."""
    bias_gyro: Float[np.ndarray, "N 3"]
    """True gyroscope bias at each sample (rad/s)."""
    bias_accel: Float[np.ndarray, "N 3"]
    """True accelerometer bias at each sample (m/s^2)."""


def gravity_vector(cfg: ImuConfig) -> Float[np.ndarray, "3"]:
    """World gravity ``(0, 0, -gravity)`` (z-up world)."""
    return np.array([0.0, 0.0, -cfg.gravity])


def imu_truth(
    spline: RigidSpline, t: Float[np.ndarray, " N"], gravity: Float[np.ndarray, "3"]
) -> tuple[Float[np.ndarray, "N 3"], Float[np.ndarray, "N 3"]]:
    """Noise-free ``(gyro, accel)`` of the body the spline moves, at ``t`` seconds."""
    s = spline.evaluate(t)
    accel = np.einsum("nji,nj->ni", s.R_world_body, s.a_world - gravity)
    return s.omega_body, accel


def white_noise(n: int, rate_hz: float, density: float, rng: np.random.Generator) -> Float[np.ndarray, "n 3"]:
    """``n`` samples of 3-axis white noise of continuous-time ``density`` at ``rate_hz``."""
    return rng.normal(0.0, density * np.sqrt(rate_hz), (n, 3))


def bias_walk(
    n: int, rate_hz: float, random_walk: float, initial_sigma: float, rng: np.random.Generator
) -> Float[np.ndarray, "n 3"]:
    """A 3-axis bias random walk of ``n`` samples (continuous-time ``random_walk`` density)."""
    start = rng.normal(0.0, initial_sigma, (1, 3))
    steps = rng.normal(0.0, random_walk / np.sqrt(rate_hz), (n - 1, 3))
    return start + np.concatenate([np.zeros((1, 3)), np.cumsum(steps, axis=0)])


def simulate_imu(
    spline: RigidSpline,
    t_ns: Int[np.ndarray, " N"],
    cfg: ImuConfig,
    rng: np.random.Generator,
    start_ns: int = 0,
) -> ImuData:
    """IMU samples at ``t_ns`` (spline time ``(t_ns - start_ns) * 1e-9`` s) with noise from ``rng``."""
    t_ns = np.asarray(t_ns, np.int64)
    gyro, accel = imu_truth(spline, (t_ns - start_ns) * 1e-9, gravity_vector(cfg))
    n = len(t_ns)
    b_g = bias_walk(n, cfg.rate_hz, cfg.gyro_random_walk, cfg.gyro_bias_sigma, rng)
    b_a = bias_walk(n, cfg.rate_hz, cfg.accel_random_walk, cfg.accel_bias_sigma, rng)
    n_g = white_noise(n, cfg.rate_hz, cfg.gyro_noise_density, rng)
    n_a = white_noise(n, cfg.rate_hz, cfg.accel_noise_density, rng)
    return ImuData(t_ns, gyro + b_g + n_g, accel + b_a + n_a, b_g, b_a)
