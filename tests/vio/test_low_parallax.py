"""A camera that stands still: tracks never reach the triangulation parallax, and the low-parallax
landmarks (VioConfig.low_parallax) are what holds the estimate still against IMU biases."""

from __future__ import annotations

import numpy as np
import pytest

from kltnet_jax.vio import Calibration, FrameObservations, ImuData, ImuNoise, VioConfig, VioState, run_vio

K = np.array([[400.0, 0, 320], [0, 400.0, 240], [0, 0, 1]])
R_IMU_CAM = np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])  # camera z = IMU x
BIAS_G, BIAS_A = np.array([0.004, -0.006, 0.008]), np.array([0.08, -0.05, 0.06])


def _still_sequence(seconds: float = 3.0, seed: int = 0):
    rng = np.random.default_rng(seed)
    T_imu_cam = np.eye(4)
    T_imu_cam[:3, :3] = R_IMU_CAM
    T_world_imu = np.eye(4)
    T_world_imu[:3, 3] = [0.0, 0.0, 1.2]
    T_cam_world = np.linalg.inv(T_world_imu @ T_imu_cam)
    # Points 2-8 m in front, spread over the image.
    uv0 = np.stack([rng.uniform(20, 620, 120), rng.uniform(20, 460, 120)], -1)
    depth = rng.uniform(2.0, 8.0, 120)
    Xc = np.c_[(uv0 - K[:2, 2]) / K[[0, 1], [0, 1]], np.ones(120)] * depth[:, None]
    T_world_cam = np.linalg.inv(T_cam_world)
    P = Xc @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]
    imu_t = np.arange(0.0, seconds + 0.05, 0.005)
    gyro = BIAS_G + rng.normal(0, 1.7e-4 * np.sqrt(200), (len(imu_t), 3))
    accel = np.array([0, 0, 9.81]) + BIAS_A + rng.normal(0, 2e-3 * np.sqrt(200), (len(imu_t), 3))
    frames = []
    for t in np.arange(0.0, seconds, 0.05):
        Xc = P @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
        uv = K[:2, :2] @ (Xc[:, :2] / Xc[:, 2:]).T + K[:2, 2:3]
        uv = uv.T + rng.normal(0, 0.3, (120, 2))
        frames.append(FrameObservations(float(t), np.arange(120), uv, np.broadcast_to(np.eye(2) / 1.5**2, (120, 2, 2))))
    return (
        frames,
        ImuData(imu_t, gyro, accel),
        Calibration(K, T_imu_cam),
        ImuNoise(1.7e-4, 2e-3, 1.9e-5, 3e-3),
        VioState(0.0, T_world_imu, np.zeros(3)),
        T_world_imu,
    )


@pytest.mark.parametrize("seed", [0, 1])
def test_a_still_camera_holds_still_only_with_low_parallax_landmarks(seed):
    frames, imu, calib, noise, init, T_true = _still_sequence(seed=seed)
    held = run_vio(frames, imu, calib, noise, init, VioConfig())
    drift = run_vio(frames, imu, calib, noise, init, VioConfig(low_parallax="wait"))
    err = lambda r: np.linalg.norm(r.T_world_imu[:, :3, 3] - T_true[:3, 3], axis=1).max()  # noqa: E731
    # Unknown biases (the prior starts them at zero): the IMU alone drifts by decimetres in 3 s.
    # Measured (seeds 0, 1): 0.43 / 0.42 m without the low-parallax landmarks, 4.1 / 6.1 mm with them.
    assert drift.num_landmarks == 0 and drift.warnings and "IMU alone" in drift.warnings[0]
    assert err(drift) > 0.05, err(drift)
    assert held.num_landmarks > 50 and held.num_low_parallax_landmarks == held.num_landmarks and not held.warnings
    assert err(held) < 0.01, err(held)
