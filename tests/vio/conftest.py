"""Fixtures shared by the VIO tests: one synthetic scene and its noise-free run, built once."""

from __future__ import annotations

import pytest

from tests.vio._scene import make_scene


@pytest.fixture(scope="session")
def scene():
    """3 s on the analytic circle, 20 Hz camera, 400 Hz IMU, ~55 tracks per frame."""
    return make_scene(duration_s=3.0, camera_hz=20.0, imu_hz=400.0, n_landmarks=300, seed=0)


@pytest.fixture(scope="session")
def perfect_run(scene):
    """``run_vio`` on exact observations (W = I / 1.5^2) and exact IMU, default config."""
    from kltnet_jax.vio import VioConfig, run_vio

    return run_vio(scene.observations(), scene.imu, scene.calib, scene.noise, scene.init, VioConfig())
