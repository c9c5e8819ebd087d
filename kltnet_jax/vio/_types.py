"""Inputs of the VIO back end: IMU samples and noise, calibration, the initial state, and one
frame's tracker-agnostic observations.  All NumPy float64, validated on construction.

Conventions (DESIGN.md): pixels are ``(x, y)`` = (column, row) with pixel centres at integers;
``T_a_b`` maps points of frame ``b`` into frame ``a`` (``T_world_imu`` is the IMU-to-world pose,
what trajectory files store).  The world frame has gravity along ``-z``.
"""

from __future__ import annotations

import dataclasses

import numpy as np


def _f64(name: str, value, shape: tuple) -> np.ndarray:
    """``value`` as a finite float64 array of ``shape`` (``-1`` = any length), or ValueError."""
    a = np.asarray(value, dtype=np.float64)
    if a.ndim != len(shape) or any(s != -1 and s != n for s, n in zip(shape, a.shape)):
        want = "(" + ", ".join("N" if s == -1 else str(s) for s in shape) + ")"
        raise ValueError(f"{name} must have shape {want}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains non-finite values")
    return a


def check_increasing(t: np.ndarray, what: str, item: str = "t_s[{i}]") -> None:
    """ValueError naming the first sample of ``t (N,)`` that does not follow its predecessor
    (``item`` formats a sample's name from its index ``i``)."""
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        raise ValueError(
            f"{what} must be strictly increasing (non-monotonic timestamps): "
            f"{item.format(i=i)} at {t[i]:.9f} s follows {item.format(i=i - 1)} at {t[i - 1]:.9f} s"
        )


def check_rigid(name: str, T: np.ndarray, tol: float = 1e-6) -> None:
    """ValueError unless ``T`` is a 4x4 rigid transform (orthonormal R, det +1, last row 0 0 0 1)."""
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=tol) or np.linalg.det(R) < 0:
        raise ValueError(f"{name}: rotation block is not a proper rotation (R^T R != I or det < 0)")
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=tol):
        raise ValueError(f"{name}: last row must be [0, 0, 0, 1], got {T[3]}")


def check_spd_2x2(name: str, W: np.ndarray, rtol: float = 1e-6) -> np.ndarray:
    """Indices of the 2x2 matrices ``W (P, 2, 2)`` that are not symmetric positive definite.

    Symmetric: ``|W01 - W10| <= rtol (|W00| + |W11|)``; positive definite (of a symmetric 2x2):
    ``det > 0`` and ``trace > 0``.
    """
    asym = np.abs(W[:, 0, 1] - W[:, 1, 0]) > rtol * (np.abs(W[:, 0, 0]) + np.abs(W[:, 1, 1]))
    det = W[:, 0, 0] * W[:, 1, 1] - W[:, 0, 1] * W[:, 1, 0]
    trace = W[:, 0, 0] + W[:, 1, 1]
    return np.flatnonzero(asym | ~(det > 0) | ~(trace > 0))


@dataclasses.dataclass(frozen=True)
class ImuData:
    """IMU samples in the IMU (body) frame.

    - ``t_s (N,)``: strictly increasing timestamps, seconds (same clock as the camera).
    - ``gyro (N, 3)``: angular velocity of the body w.r.t. the world, in the body frame, rad/s.
    - ``accel (N, 3)``: specific force ``R_world_imu^T (a_world - g)``, m/s^2 (reads ``+9.81`` on
      ``z`` when level and at rest with gravity ``g = (0, 0, -9.81)``).
    """

    t_s: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray

    def __post_init__(self):
        t = _f64("ImuData.t_s", self.t_s, (-1,))
        n = t.shape[0]
        object.__setattr__(self, "t_s", t)
        object.__setattr__(self, "gyro", _f64("ImuData.gyro", self.gyro, (n, 3)))
        object.__setattr__(self, "accel", _f64("ImuData.accel", self.accel, (n, 3)))
        if n < 2:
            raise ValueError(f"ImuData needs at least 2 samples, got {n}")
        check_increasing(t, "ImuData.t_s")


@dataclasses.dataclass(frozen=True)
class ImuNoise:
    """Continuous-time IMU noise, with the meaning of EuRoC's ``sensor.yaml``.

    - ``gyro_noise_density``: rad/s/sqrt(Hz) (white noise on the gyro).
    - ``accel_noise_density``: m/s^2/sqrt(Hz).
    - ``gyro_random_walk``: rad/s^2/sqrt(Hz) (bias diffusion).
    - ``accel_random_walk``: m/s^3/sqrt(Hz).

    GTSAM's preintegration takes the squares as continuous-time covariances and discretises them
    with each sample's ``dt`` itself.  Defaults: EuRoC's ADIS16448 values.
    """

    gyro_noise_density: float = 1.6968e-04
    accel_noise_density: float = 2.0000e-03
    gyro_random_walk: float = 1.9393e-05
    accel_random_walk: float = 3.0000e-03

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = float(getattr(self, f.name))
            if not np.isfinite(v) or v <= 0:
                raise ValueError(f"ImuNoise.{f.name} must be finite and > 0, got {v!r}")
            object.__setattr__(self, f.name, v)


@dataclasses.dataclass(frozen=True)
class Calibration:
    """Pinhole intrinsics and the camera-IMU extrinsic.

    - ``K (3, 3)``: pinhole matrix of the (already undistorted) pixels the observations are in.
    - ``T_imu_cam (4, 4)``: camera-to-IMU transform (maps camera-frame points into the IMU frame),
      so ``T_world_cam = T_world_imu @ T_imu_cam``; EuRoC's ``T_BS`` of the camera.
    """

    K: np.ndarray
    T_imu_cam: np.ndarray

    def __post_init__(self):
        K = _f64("Calibration.K", self.K, (3, 3))
        if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0.0, 0.0, 1.0]) or K[1, 0] != 0:
            raise ValueError(f"Calibration.K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, got {K}")
        T = _f64("Calibration.T_imu_cam", self.T_imu_cam, (4, 4))
        check_rigid("Calibration.T_imu_cam", T)
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "T_imu_cam", T)


@dataclasses.dataclass(frozen=True)
class VioState:
    """A navigation state: pose, velocity and IMU biases at time ``t_s``.

    - ``T_world_imu (4, 4)``: IMU-to-world pose.
    - ``v_world (3,)``: velocity of the IMU origin in the world frame, m/s.
    - ``bias_gyro (3,)``, ``bias_accel (3,)``: additive biases (measured = true + bias).
    """

    t_s: float
    T_world_imu: np.ndarray
    v_world: np.ndarray
    bias_gyro: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))
    bias_accel: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))

    def __post_init__(self):
        t = float(self.t_s)
        if not np.isfinite(t):
            raise ValueError(f"VioState.t_s must be finite, got {self.t_s!r}")
        object.__setattr__(self, "t_s", t)
        T = _f64("VioState.T_world_imu", self.T_world_imu, (4, 4))
        check_rigid("VioState.T_world_imu", T)
        object.__setattr__(self, "T_world_imu", T)
        for name in ("v_world", "bias_gyro", "bias_accel"):
            object.__setattr__(self, name, _f64(f"VioState.{name}", getattr(self, name), (3,)))


@dataclasses.dataclass(frozen=True)
class FrameObservations:
    """One camera frame's feature observations, whatever tracker made them.

    - ``t_s``: frame timestamp, seconds (the IMU's clock).
    - ``track_ids (P,)``: int64, unique within the frame; the same id in two frames is the same
      scene point (a tracker that loses and re-seeds a slot must give it a new id).
    - ``uv (P, 2)``: undistorted pixel positions ``(x, y)``, pixel centres at integers.
    - ``W (P, 2, 2)``: information (inverse covariance) of each position, in 1/px^2, symmetric
      positive definite.  See :func:`pixel_information` for turning a tracker's weights into it.
    """

    t_s: float
    track_ids: np.ndarray
    uv: np.ndarray
    W: np.ndarray

    def __post_init__(self):
        t = float(self.t_s)
        if not np.isfinite(t):
            raise ValueError(f"FrameObservations.t_s must be finite, got {self.t_s!r}")
        object.__setattr__(self, "t_s", t)
        ids = np.asarray(self.track_ids)
        if ids.ndim != 1 or (ids.size and not np.issubdtype(ids.dtype, np.integer)):
            raise ValueError(f"FrameObservations.track_ids must be a 1-D integer array, got {ids.dtype} {ids.shape}")
        ids = ids.astype(np.int64)
        if np.unique(ids).size != ids.size:
            raise ValueError(f"FrameObservations at t = {t:.6f}: track_ids are not unique")
        p = ids.shape[0]
        uv = _f64(f"FrameObservations.uv (t = {t:.6f})", self.uv, (p, 2))
        W = _f64(f"FrameObservations.W (t = {t:.6f})", self.W, (p, 2, 2))
        bad = check_spd_2x2("W", W)
        if bad.size:
            i = int(bad[0])
            raise ValueError(
                f"FrameObservations.W at t = {t:.6f} is not symmetric positive definite for "
                f"{bad.size} observation(s), first track id {int(ids[i])}: W = {W[i].tolist()}"
            )
        object.__setattr__(self, "track_ids", ids)
        object.__setattr__(self, "uv", uv)
        object.__setattr__(self, "W", W)
