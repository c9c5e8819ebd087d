"""IMU preintegration on GTSAM: parameters from the noise densities, integration between two
camera times, and the input checks that keep every keyframe interval covered by samples."""

from __future__ import annotations

import gtsam
import numpy as np

from ._types import ImuData, ImuNoise


def preintegration_params(
    noise: ImuNoise, gravity: float, integration_sigma: float
) -> gtsam.PreintegrationCombinedParams:
    """``PreintegrationCombinedParams`` for gravity ``(0, 0, -gravity)`` in the world frame.

    GTSAM's covariances are continuous-time (it divides by each sample's ``dt``), so they are the
    squared densities; the bias random walks enter the CombinedImuFactor the same way.
    """
    params = gtsam.PreintegrationCombinedParams(np.array([0.0, 0.0, -float(gravity)]))
    eye = np.eye(3)
    params.setGyroscopeCovariance(noise.gyro_noise_density**2 * eye)
    params.setAccelerometerCovariance(noise.accel_noise_density**2 * eye)
    params.setIntegrationCovariance(float(integration_sigma) ** 2 * eye)
    params.setBiasOmegaCovariance(noise.gyro_random_walk**2 * eye)
    params.setBiasAccCovariance(noise.accel_random_walk**2 * eye)
    return params


def integrate(pim: gtsam.PreintegratedCombinedMeasurements, imu: ImuData, t0: float, t1: float) -> None:
    """Add the IMU motion over ``[t0, t1]`` to ``pim``: the pieces of :func:`integration_pieces` at
    the preintegration's bias estimate."""
    bias = pim.biasHat()
    accel, gyro, dt = integration_pieces(imu, t0, t1, bias.accelerometer(), bias.gyroscope())
    for a, w, d in zip(accel, gyro, dt):
        if d > 0:
            pim.integrateMeasurement(a, w, float(d))


def integration_pieces(
    imu: ImuData, t0: float, t1: float, accel_bias: np.ndarray, gyro_bias: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The measurements ``(accel (n, 3), gyro (n, 3), dt (n,))`` that integrate the IMU motion over
    ``[t0, t1]`` (none if ``t1 <= t0``), for any preintegration (GTSAM's or
    ``kltnet_jax.vio.jax_backend``'s) linearised at the given biases.

    The interval is cut at every sample time inside it; each piece integrates the linear
    interpolation of the samples at its midpoint, held constant over the piece (GTSAM's model of
    one measurement).  Outside the samples the edge value is held.

    GTSAM rotates a piece's specific force by the attitude at the piece's *start* (an Euler step),
    which is first order in the sample period: the specific force holds gravity (~9.8 m/s^2), so
    rotating at ~1 rad/s it gains up to ``0.5 |w| |f| dt`` of spurious acceleration per piece (on
    the tests' trajectory at 400 Hz: 1.0 mm and 1.9 mm/s off after 1 s of IMU alone, a drift
    that vision does not fully remove).  Over a piece of length ``dt``,
    ``int_0^dt R0 exp(w t) f dt = R0 (f + dt/2 w x f) dt + O(dt^3)``, so each piece is fed
    ``f + dt/2 (w - b_g) x (f - b_a)`` (biases: the preintegration's linearisation point), which
    makes the increments second order (2 um and 15 um/s in the same test).
    """
    if t1 <= t0:
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0,))
    i0, i1 = np.searchsorted(imu.t_s, [t0, t1], side="right")
    edges = np.concatenate([[t0], imu.t_s[i0:i1][imu.t_s[i0:i1] < t1], [t1]])
    mid = 0.5 * (edges[:-1] + edges[1:])
    dt = np.diff(edges)
    lo, hi = max(int(i0) - 1, 0), min(int(i1) + 1, imu.t_s.shape[0])
    ts = imu.t_s[lo:hi]
    gyro = np.stack([np.interp(mid, ts, imu.gyro[lo:hi, k]) for k in range(3)], axis=-1)
    accel = np.stack([np.interp(mid, ts, imu.accel[lo:hi, k]) for k in range(3)], axis=-1)
    w_true = gyro - np.asarray(gyro_bias, np.float64)
    f_true = accel - np.asarray(accel_bias, np.float64)
    accel = accel + 0.5 * dt[:, None] * np.cross(w_true, f_true)
    return accel, gyro, dt


def check_imu_covers(imu: ImuData, frame_t_s: np.ndarray, edge_tolerance_s: float) -> None:
    """ValueError unless the IMU spans the frames and every frame interval holds a sample.

    Keyframe intervals are unions of frame intervals, so this also rules out an empty IMU
    between keyframes before any work is done.  The first and last frames may lie up to
    ``edge_tolerance_s`` outside the samples (the edge value is held there).
    """
    if imu.t_s[0] > frame_t_s[0] + edge_tolerance_s or imu.t_s[-1] < frame_t_s[-1] - edge_tolerance_s:
        raise ValueError(
            f"IMU samples span [{imu.t_s[0]:.6f}, {imu.t_s[-1]:.6f}] s but the frames span "
            f"[{frame_t_s[0]:.6f}, {frame_t_s[-1]:.6f}] s"
        )
    # Samples in (t_k, t_{k+1}] for every consecutive pair of frames.
    counts = np.diff(np.searchsorted(imu.t_s, frame_t_s, side="right"))
    empty = np.flatnonzero(counts == 0)
    if empty.size:
        k = int(empty[0])
        raise ValueError(
            f"empty IMU between frames {k} and {k + 1} (t = {frame_t_s[k]:.6f} s and "
            f"{frame_t_s[k + 1]:.6f} s): no IMU sample in that interval ({empty.size} such interval(s))"
        )
