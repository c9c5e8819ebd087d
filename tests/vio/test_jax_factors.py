"""Every factor of the GTSAM back end, in JAX, against GTSAM's own error (float64, random values)."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import B, L, V, X

from kltnet_jax.vio import ImuNoise
from kltnet_jax.vio._imu import preintegration_params
from kltnet_jax.vio.jax_backend import (
    PreintegrationNoise,
    imu_error,
    imu_factor_covariance,
    mahalanobis_sq,
    pose_prior_error,
    preintegrate,
    projection_error,
    robust_loss,
)


def _pose(rng, rot=0.6, trans=1.0):
    return gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(0, rot, 3)), rng.normal(0, trans, 3))


def _rt(pose):
    return pose.rotation().matrix(), pose.translation()


def test_pose_prior_equals_gtsam(x64, rng):
    for _ in range(5):
        prior, pose = _pose(rng), _pose(rng)
        sigmas = rng.uniform(0.01, 0.5, 6)
        f = gtsam.PriorFactorPose3(X(0), prior, gtsam.noiseModel.Diagonal.Sigmas(sigmas))
        v = gtsam.Values()
        v.insert(X(0), pose)
        e = np.asarray(pose_prior_error(*_rt(pose), *_rt(prior)))
        np.testing.assert_allclose(e, f.unwhitenedError(v), atol=1e-12)
        cost = float(robust_loss(mahalanobis_sq(e, np.diag(sigmas**-2.0)), "none", 0.0))
        assert cost == pytest.approx(f.error(v), rel=1e-12)


def test_combined_imu_factor_equals_gtsam(x64, rng):
    noise = ImuNoise()
    n = 120
    accel = np.array([0.2, -0.1, 9.81]) + rng.normal(0, 0.8, (n, 3))
    gyro = rng.normal(0, 0.7, (n, 3))
    dt = np.full(n, 0.005)
    bias_hat = rng.normal(0, 0.02, 6)
    pim = gtsam.PreintegratedCombinedMeasurements(
        preintegration_params(noise, 9.81, 1e-4), gtsam.imuBias.ConstantBias(bias_hat[:3], bias_hat[3:])
    )
    for a, w, d in zip(accel, gyro, dt):
        pim.integrateMeasurement(a, w, float(d))
    ours = preintegrate(accel, gyro, dt, bias_hat, PreintegrationNoise.from_imu_noise(noise, 1e-4))
    f = gtsam.CombinedImuFactor(X(0), V(0), X(1), V(1), B(0), B(1), pim)
    cov = np.asarray(imu_factor_covariance(ours))
    np.testing.assert_allclose(cov, f.noiseModel().covariance(), rtol=1e-9, atol=1e-12 * np.abs(cov).max())
    info = np.linalg.inv(cov)
    for _ in range(5):
        pi, pj = _pose(rng, 0.4), _pose(rng, 0.4)
        vi, vj = rng.normal(0, 1, (2, 3))
        bi, bj = bias_hat + rng.normal(0, 0.01, 6), bias_hat + rng.normal(0, 0.01, 6)
        v = gtsam.Values()
        v.insert(X(0), pi)
        v.insert(X(1), pj)
        v.insert(V(0), vi)
        v.insert(V(1), vj)
        v.insert(B(0), gtsam.imuBias.ConstantBias(bi[:3], bi[3:]))
        v.insert(B(1), gtsam.imuBias.ConstantBias(bj[:3], bj[3:]))
        e = np.asarray(imu_error(ours, *_rt(pi), vi, bi, *_rt(pj), vj, bj, [0.0, 0.0, -9.81]))
        np.testing.assert_allclose(e, f.unwhitenedError(v), atol=1e-10)
        assert float(robust_loss(mahalanobis_sq(e, info), "none", 0.0)) == pytest.approx(f.error(v), rel=1e-8)


@pytest.mark.parametrize("kernel", ["none", "huber", "cauchy"])
def test_robust_projection_factor_equals_gtsam(x64, rng, kernel):
    K = gtsam.Cal3_S2(458.6, 457.3, 0.0, 367.2, 248.4)
    body_P_cam = gtsam.Pose3(gtsam.Rot3.Expmap([0.01, -0.02, 1.55]), np.array([-0.02, -0.06, 0.01]))
    k = 1.5
    for _ in range(6):
        A = rng.normal(size=(2, 2))
        W = A @ A.T + 0.2 * np.eye(2)
        base = gtsam.noiseModel.Gaussian.Information(W)
        model = base
        if kernel != "none":
            m = gtsam.noiseModel.mEstimator
            model = gtsam.noiseModel.Robust.Create((m.Huber if kernel == "huber" else m.Cauchy).Create(k), base)
        pose = _pose(rng, 0.3, 0.5)
        cam = gtsam.PinholeCameraCal3_S2(pose.compose(body_P_cam), K)
        point = cam.backproject(rng.uniform([50, 50], [700, 430]), rng.uniform(1, 8))
        measured = cam.project(point) + rng.normal(0, 3, 2)
        f = gtsam.GenericProjectionFactorCal3_S2(measured, model, X(0), L(0), K, body_P_cam)
        v = gtsam.Values()
        v.insert(X(0), pose)
        v.insert(L(0), point)
        Kv = np.array([K.fx(), K.fy(), K.skew(), K.px(), K.py()])
        e = np.asarray(projection_error(*_rt(pose), *_rt(body_P_cam), Kv, point, measured))
        np.testing.assert_allclose(e, f.unwhitenedError(v), atol=1e-9)
        cost = float(robust_loss(mahalanobis_sq(e, W), kernel, k))
        assert cost == pytest.approx(f.error(v), rel=1e-10)


def test_unknown_kernel_is_refused():
    with pytest.raises(ValueError, match="unknown kernel"):
        robust_loss(np.ones(2), "tukey", 1.0)
