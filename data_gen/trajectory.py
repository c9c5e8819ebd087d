"""A camera + IMU rig moving along a C2 spline fitted to a random :class:`CameraPath`.

``CameraPath`` interpolates positions piecewise-linearly, so its acceleration jumps; an IMU needs a
C2 motion.  :func:`rig_trajectory` samples the path's camera poses at knots ``knot_spacing`` apart,
moves them to the IMU (``T_world_imu = T_world_cam T_imu_cam^-1``) and uses them as control poses of
a :class:`data_gen.spline.RigidSpline` of the IMU.  At 20 Hz and 0.05 s knots the control poses
are one per frame, so the motion variants ('smooth', 'slow', 'rotation_burst') keep their
statistics; the spline only rounds the path's kinks.

Time: frame ``j`` is at ``j * camera_period_ns`` after the start, IMU sample ``k`` at
``k * imu_period_ns`` (integer nanoseconds, so timestamps are exact); the spline runs on seconds
since the first frame.  ``poses(tau)`` takes *frame* time like ``CameraPath.poses``, so the renderer
(including motion-blur sub-exposures) treats both kinds of trajectory alike.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from jaxtyping import Float, Int

from kltnet_jax.geometry import invert_pose, make_pose, rotation_from_axis_angle

from .camera_path import CameraPath
from .config import ImuConfig
from .spline import RigidSpline, extend_controls, rigid_spline


def imu_T_cam(cfg: ImuConfig) -> Float[np.ndarray, "4 4"]:
    """``T_imu_cam`` (camera-to-IMU, float64) from the config's rotation vector and translation."""
    R = rotation_from_axis_angle(np.deg2rad(np.asarray(cfg.cam_rotvec_deg, np.float64)))
    return make_pose(R, np.asarray(cfg.cam_translation, np.float64))


def period_ns(rate_hz: float) -> int:
    """A sensor period in whole nanoseconds."""
    if rate_hz <= 0:
        raise ValueError(f"rate must be positive, got {rate_hz}")
    return int(round(1e9 / rate_hz))


@dataclasses.dataclass(frozen=True)
class RigTrajectory:
    """The IMU's C2 trajectory with the camera rigidly attached."""

    spline: RigidSpline
    """``T_world_imu(t)``, ``t`` in seconds since the first frame."""
    T_imu_cam: Float[np.ndarray, "4 4"]
    """Camera-to-IMU extrinsic."""
    frames: int
    """Number of camera frames ``T``."""
    camera_period_ns: int
    """Frame period (ns)."""
    imu_period_ns: int
    """IMU sample period (ns)."""

    @property
    def duration_ns(self) -> int:
        """Time from the first to the last frame (ns)."""
        return (self.frames - 1) * self.camera_period_ns

    def camera_times_ns(self) -> Int[np.ndarray, " T"]:
        """Frame times (ns since the first frame)."""
        return np.arange(self.frames, dtype=np.int64) * self.camera_period_ns

    def imu_times_ns(self) -> Int[np.ndarray, " N"]:
        """IMU sample times (ns since the first frame) covering the first to the last frame."""
        return np.arange(self.duration_ns // self.imu_period_ns + 1, dtype=np.int64) * self.imu_period_ns

    def T_world_imu(self, t: Float[np.ndarray, " N"]) -> Float[np.ndarray, "N 4 4"]:
        """IMU-to-world poses at ``t`` seconds."""
        return self.spline.poses(t)

    def T_world_cam(self, t: Float[np.ndarray, " N"]) -> Float[np.ndarray, "N 4 4"]:
        """Camera-to-world poses at ``t`` seconds."""
        return self.spline.poses(t) @ self.T_imu_cam

    def poses(self, tau: Float[np.ndarray, " N"]) -> Float[np.ndarray, "N 4 4"]:
        """``T_world_cam (N, 4, 4)`` at frame times ``tau`` (the interface of ``CameraPath.poses``)."""
        t = np.asarray(tau, np.float64) * (self.camera_period_ns * 1e-9)
        return self.T_world_cam(np.clip(t, 0.0, self.spline.t_end))


def rig_trajectory(path: CameraPath, cfg: ImuConfig) -> RigTrajectory:
    """Fit the rig's C2 spline to ``path`` (see the module docstring); no randomness is drawn."""
    if path.frames < 2:
        raise ValueError("an IMU trajectory needs at least 2 frames")
    cam_ns, imu_ns = period_ns(cfg.camera_rate_hz), period_ns(cfg.rate_hz)
    duration = (path.frames - 1) * cam_ns * 1e-9
    segments = max(1, int(round(duration / cfg.knot_spacing)))
    dt = duration / segments
    knot_t = np.arange(segments + 1) * dt
    T_imu_cam = imu_T_cam(cfg)
    # Path frame time of knot k is knot_t / frame period; the path is sampled, not extrapolated.
    tau = np.minimum(knot_t / (cam_ns * 1e-9), path.frames - 1)
    T_world_imu = path.poses(tau) @ invert_pose(T_imu_cam)
    R, p = extend_controls(T_world_imu[:, :3, :3], T_world_imu[:, :3, 3])
    return RigTrajectory(rigid_spline(0.0, dt, R, p), T_imu_cam, path.frames, cam_ns, imu_ns)
