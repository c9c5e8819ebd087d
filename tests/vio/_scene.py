"""A synthetic visual-inertial sequence with exact IMU and exact projections.

The IMU flies a circle of radius ``r`` (counter-clockwise, yaw along the direction of travel)
with a sinusoidal height and sinusoidal roll and pitch.  With ``R = Rz(psi) Ry(theta) Rx(phi)``:

- ``gyro = [phi', 0, 0] + Rx^T [0, theta', 0] + Rx^T Ry^T [0, 0, psi']`` (body angular velocity,
  the ZYX Euler-rate identity),
- ``accel = R^T (a_world - g)`` with ``g = (0, 0, -9.81)`` and the analytic second derivative of
  the position.

The camera looks forward (camera z = IMU x).  Landmarks lie on a cylindrical wall around the
circle; a landmark is observed while it projects inside the image in front of the camera, with one
track id per contiguous run of frames.  Used by the tests and by ``speed_vio.py``.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from kltnet_jax.vio import Calibration, FrameObservations, ImuData, ImuNoise, VioState, segment_track_ids

G = 9.81


def rot_x(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_z(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


@dataclasses.dataclass(frozen=True)
class Motion:
    """The analytic trajectory's parameters (SI units)."""

    radius: float = 3.0
    omega: float = 2 * np.pi / 8.0  # one circle in 8 s
    z0: float = 1.0
    z_amp: float = 0.3
    z_freq: float = 1.5
    roll_amp: float = 0.10
    roll_freq: float = 2.1
    pitch_amp: float = 0.08
    pitch_freq: float = 1.7

    def state(self, t: float):
        """``(R_world_imu, p, v, a_world, gyro_body)`` at time ``t``."""
        r, w = self.radius, self.omega
        p = np.array([r * np.cos(w * t), r * np.sin(w * t), self.z0 + self.z_amp * np.sin(self.z_freq * t)])
        v = np.array(
            [-r * w * np.sin(w * t), r * w * np.cos(w * t), self.z_amp * self.z_freq * np.cos(self.z_freq * t)]
        )
        a = np.array(
            [
                -r * w * w * np.cos(w * t),
                -r * w * w * np.sin(w * t),
                -self.z_amp * self.z_freq**2 * np.sin(self.z_freq * t),
            ]
        )
        psi, dpsi = w * t + np.pi / 2, w
        th = self.pitch_amp * np.sin(self.pitch_freq * t + 0.3)
        dth = self.pitch_amp * self.pitch_freq * np.cos(self.pitch_freq * t + 0.3)
        ph = self.roll_amp * np.sin(self.roll_freq * t)
        dph = self.roll_amp * self.roll_freq * np.cos(self.roll_freq * t)
        Rx, Ry = rot_x(ph), rot_y(th)
        R = rot_z(psi) @ Ry @ Rx
        gyro = np.array([dph, 0, 0]) + Rx.T @ np.array([0, dth, 0]) + Rx.T @ Ry.T @ np.array([0, 0, dpsi])
        return R, p, v, a, gyro


# Camera z forward along IMU x, camera x along -IMU y, camera y along -IMU z.
R_IMU_CAM = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def T_imu_cam_default() -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R_IMU_CAM
    T[:3, 3] = [0.05, -0.02, 0.01]
    return T


@dataclasses.dataclass(frozen=True)
class Scene:
    frame_t: np.ndarray  # (F,)
    T_world_imu: np.ndarray  # (F, 4, 4) ground truth
    v_world: np.ndarray  # (F, 3)
    imu: ImuData
    calib: Calibration
    noise: ImuNoise
    init: VioState
    points: np.ndarray  # (M, 3)
    uv: np.ndarray  # (F, M, 2) exact projections
    visible: np.ndarray  # (F, M)
    track_ids: np.ndarray  # (F, M), -1 where not visible

    def observations(self, uv=None, W=None, sigma_px: float = 1.5) -> list[FrameObservations]:
        """Per-frame observations; ``uv (F, M, 2)`` and ``W (F, M, 2, 2)`` override the exact ones."""
        uv = self.uv if uv is None else uv
        out = []
        for f in range(len(self.frame_t)):
            m = self.visible[f]
            Wf = np.broadcast_to(np.eye(2) / sigma_px**2, (int(m.sum()), 2, 2)) if W is None else W[f][m]
            out.append(FrameObservations(self.frame_t[f], self.track_ids[f][m], uv[f][m], Wf))
        return out


def make_scene(
    *,
    duration_s: float = 3.0,
    camera_hz: float = 20.0,
    imu_hz: float = 400.0,
    n_landmarks: int = 300,
    seed: int = 0,
    motion: Motion = Motion(),
    image_size: tuple[int, int] = (640, 480),
    focal: float = 400.0,
) -> Scene:
    rng = np.random.default_rng(seed)
    W_img, H_img = image_size
    K = np.array([[focal, 0, (W_img - 1) / 2], [0, focal, (H_img - 1) / 2], [0, 0, 1.0]])
    T_imu_cam = T_imu_cam_default()

    imu_t = np.arange(0.0, duration_s + 1e-9, 1.0 / imu_hz)
    gyro, accel = [], []
    for t in imu_t:
        R, _, _, a, w = motion.state(t)
        gyro.append(w)
        accel.append(R.T @ (a - np.array([0.0, 0.0, -G])))
    imu = ImuData(imu_t, np.array(gyro), np.array(accel))

    n_frames = int(np.floor(duration_s * camera_hz + 1e-9)) + 1
    frame_t = np.arange(n_frames) / camera_hz
    T_wi, vel = [], []
    for t in frame_t:
        R, p, v, _, _ = motion.state(t)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, p
        T_wi.append(T)
        vel.append(v)
    T_wi, vel = np.array(T_wi), np.array(vel)

    ang = rng.uniform(0, 2 * np.pi, n_landmarks)
    rad = rng.uniform(6.0, 8.0, n_landmarks)
    points = np.stack([rad * np.cos(ang), rad * np.sin(ang), rng.uniform(-1.0, 3.0, n_landmarks)], axis=-1)

    T_cw = np.linalg.inv(T_wi @ T_imu_cam)
    Xc = np.einsum("fij,mj->fmi", T_cw[:, :3, :3], points) + T_cw[:, None, :3, 3]
    z = Xc[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.einsum("ij,fmj->fmi", K[:2, :2], Xc[..., :2] / z[..., None]) + K[:2, 2]
    margin = 5.0
    visible = (
        (z > 0.5)
        & (uv[..., 0] > margin)
        & (uv[..., 0] < W_img - 1 - margin)
        & (uv[..., 1] > margin)
        & (uv[..., 1] < H_img - 1 - margin)
    )
    track_ids = segment_track_ids(visible)
    init = VioState(0.0, T_wi[0], vel[0])
    # EuRoC's densities; the data themselves are noise-free.
    return Scene(
        frame_t,
        T_wi,
        vel,
        imu,
        Calibration(K, T_imu_cam),
        ImuNoise(),
        init,
        points,
        np.where(visible[..., None], uv, 0.0),
        visible,
        track_ids,
    )
