"""The JAX IMU preintegration against GTSAM's ``PreintegratedCombinedMeasurements`` (float64):
increments, bias Jacobians (through GTSAM's first-order bias-corrected prediction), covariance,
on simulated and on real EuRoC IMU samples."""

from __future__ import annotations

from pathlib import Path

import gtsam
import jax
import jax.numpy as jnp
import jaxlie
import numpy as np
import pytest

from kltnet_jax.vio import ImuData, ImuNoise
from kltnet_jax.vio._imu import integration_pieces, preintegration_params
from kltnet_jax.vio.jax_backend import PreintegrationNoise, predict, preintegrate

REAL_IMU = Path(__file__).resolve().parents[2].parent / "shared" / "realdata" / "euroc_V1_02_medium_imu_gt_40s"
GRAVITY = 9.81
SIGMA_INT = 1e-4


def _gtsam(accel, gyro, dt, bias_hat, noise):
    pim = gtsam.PreintegratedCombinedMeasurements(
        preintegration_params(noise, GRAVITY, SIGMA_INT), gtsam.imuBias.ConstantBias(bias_hat[:3], bias_hat[3:])
    )
    for a, w, d in zip(accel, gyro, dt):
        pim.integrateMeasurement(a, w, float(d))
    return pim


def _compare(accel, gyro, dt, bias_hat, noise, rng):
    ours = preintegrate(accel, gyro, dt, bias_hat, PreintegrationNoise.from_imu_noise(noise, SIGMA_INT))
    ref = _gtsam(accel, gyro, dt, bias_hat, noise)
    assert float(ours.dt) == pytest.approx(ref.deltaTij(), abs=1e-12)
    np.testing.assert_allclose(np.asarray(jaxlie.SO3.exp(ours.xi[:3]).as_matrix()), ref.deltaRij().matrix(), atol=1e-12)
    np.testing.assert_allclose(np.asarray(ours.xi[3:6]), ref.deltaPij(), atol=1e-12)
    np.testing.assert_allclose(np.asarray(ours.xi[6:]), ref.deltaVij(), atol=1e-12)
    C = ref.preintMeasCov()
    np.testing.assert_allclose(np.asarray(ours.cov), C, rtol=1e-9, atol=1e-12 * np.abs(C).max())
    # Bias Jacobians: GTSAM predicts at another bias by first-order correction of its increments.
    for _ in range(3):
        bias = bias_hat + rng.normal(0, 1, 6) * np.array([0.02, 0.02, 0.02, 0.003, 0.003, 0.003])
        R_i = gtsam.Rot3.Expmap(rng.normal(0, 0.5, 3))
        state = gtsam.NavState(R_i, rng.normal(0, 2, 3), rng.normal(0, 1, 3))
        want = ref.predict(state, gtsam.imuBias.ConstantBias(bias[:3], bias[3:]))
        R, p, v = predict(ours, R_i.matrix(), state.position(), state.velocity(), bias, [0.0, 0.0, -GRAVITY])
        np.testing.assert_allclose(np.asarray(R), want.attitude().matrix(), atol=1e-12)
        np.testing.assert_allclose(np.asarray(p), want.position(), atol=1e-11)
        np.testing.assert_allclose(np.asarray(v), want.velocity(), atol=1e-11)
    return ours


def test_simulated_imu_equals_gtsam(x64, rng):
    n = 300
    accel = np.array([0.3, -0.2, 9.7]) + rng.normal(0, 1.0, (n, 3))
    gyro = rng.normal(0, 1.2, (n, 3))
    dt = 0.004 + 0.002 * rng.random(n)
    bias_hat = np.array([0.1, -0.05, 0.2, 0.01, 0.02, -0.03])
    ours = _compare(accel, gyro, dt, bias_hat, ImuNoise(), rng)
    # The bias Jacobian is the derivative of the recursion at its linearisation point.
    J = jax.jacfwd(lambda b: preintegrate(accel, gyro, dt, b, PreintegrationNoise.from_imu_noise(ImuNoise())).xi)
    np.testing.assert_allclose(np.asarray(J(jnp.asarray(bias_hat))), np.asarray(ours.H_bias), atol=1e-12)


@pytest.mark.skipif(not REAL_IMU.is_dir(), reason=f"{REAL_IMU} is not here (the project's shared/ folder)")
def test_real_euroc_imu_equals_gtsam(x64, rng):
    """Three keyframe intervals of the real V1_02 IMU (200 Hz, ~0.5 s each, the back end's own
    pieces between camera-like times), at the ground truth's bias scale."""
    raw = np.loadtxt(REAL_IMU / "mav0" / "imu0" / "data.csv", delimiter=",", comments="#")
    imu = ImuData(raw[:, 0] * 1e-9, raw[:, 1:4], raw[:, 4:7])
    bias_hat = np.array([-0.02, 0.1, 0.07, -0.002, 0.02, 0.08])
    for t0 in imu.t_s[0] + np.array([1.003, 11.017, 27.5]):
        accel, gyro, dt = integration_pieces(imu, t0, t0 + 0.5, bias_hat[:3], bias_hat[3:])
        assert 99 <= len(dt) <= 102
        _compare(accel, gyro, dt, bias_hat, ImuNoise(), rng)


def test_padding_changes_nothing_and_one_program_serves_any_content(x64, rng):
    """Pieces with dt = 0 are skipped: an interval padded to a fixed length gives the unpadded
    result, and intervals of different content run one compiled program."""
    noise = PreintegrationNoise.from_imu_noise(ImuNoise())
    f = jax.jit(lambda a, w, d, b: preintegrate(a, w, d, b, noise))
    bias = jnp.zeros(6)
    a, w, d = rng.normal(0, 1, (40, 3)), rng.normal(0, 1, (40, 3)), np.full(40, 0.005)
    pad = lambda x, k: np.concatenate([x, np.ones((k,) + x.shape[1:])])  # noqa: E731
    full = f(pad(a, 24), pad(w, 24), np.concatenate([d, np.zeros(24)]), bias)
    alone = preintegrate(a, w, d, bias, noise)
    for u, v in zip(full, alone):
        np.testing.assert_allclose(np.asarray(u), np.asarray(v), atol=1e-15)
    other = f(rng.normal(0, 1, (64, 3)), rng.normal(0, 1, (64, 3)), np.full(64, 0.003), bias)
    assert float(other.dt) == pytest.approx(64 * 0.003)
    assert f._cache_size() == 1
