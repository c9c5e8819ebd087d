"""The VIO on the JAX back end (``VioConfig(backend="jax")``): the same sliding window as GTSAM's,
solved and marginalised in JAX.  One worker runs them all, so the window's programs compile once."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from kltnet_jax.vio import ImuData, VioConfig, ate, run_vio, segment_track_ids

pytestmark = pytest.mark.xdist_group("jax_vio")

JAX = VioConfig(backend="jax")


def _ate(res, scene, alignment="se3"):
    return ate(res.t_s, res.T_world_imu, scene.frame_t, scene.T_world_imu, alignment=alignment).rmse_m


@pytest.fixture(scope="module")
def jax_perfect_run(scene):
    return run_vio(scene.observations(), scene.imu, scene.calib, scene.noise, scene.init, JAX)


def test_zero_noise_recovers_ground_truth(scene, jax_perfect_run, perfect_run):
    """Exact tracks and IMU: every keyframe within 0.1 mm of the truth, unaligned (measured
    1.1 um after SE(3) alignment), through eight marginalisations; the window's bookkeeping is the
    GTSAM back end's, so on exact data it makes the same landmarks and factors."""
    res = jax_perfect_run
    kf = res.frame_index
    err = np.linalg.norm(res.T_world_imu[:, :3, 3] - scene.T_world_imu[kf, :3, 3], axis=1)
    assert err.max() < 1e-4, err.max()
    assert _ate(res, scene, "none") < 1e-4
    assert np.abs(res.v_world - scene.v_world[kf]).max() < 1e-3
    assert len(res.t_s) > VioConfig().window_keyframes + 5
    assert res.failures == () and res.warnings == ()
    assert res.num_landmarks == perfect_run.num_landmarks > 50
    assert res.num_projection_factors == perfect_run.num_projection_factors


def _noisy(scene, seed=0):
    rng = np.random.default_rng(seed)
    uv = scene.uv + rng.normal(0, 0.7, scene.uv.shape)
    n, imu = scene.noise, scene.imu
    rate = np.sqrt(1.0 / np.median(np.diff(imu.t_s)))
    gyro = imu.gyro + rng.normal(0, n.gyro_noise_density * rate, imu.gyro.shape) + 0.01
    accel = imu.accel + rng.normal(0, n.accel_noise_density * rate, imu.accel.shape) + 0.05
    return scene.observations(uv=uv), ImuData(imu.t_s, gyro, accel)


@pytest.mark.parametrize(
    "config, rel",
    [
        # A window over the whole run, solved to convergence: the same problem, the same optimum
        # (measured: 20.694 mm on both).
        (VioConfig(window_keyframes=20, optimizer_iterations=50, error_tolerance=1e-12), 1e-3),
        # The default window, which marginalises differently (GTSAM keeps the oldest keyframe's
        # landmarks in a dense marginal, the JAX window takes them out with it, as VINS-Mono
        # does) and stops after 3 steps: measured 20.32 mm (GTSAM) and 20.98 mm (JAX).
        (VioConfig(), 0.05),
    ],
)
def test_noisy_run_matches_gtsam(scene, config, rel):
    """Noisy pixels (0.7 px), IMU noise and unmodelled biases: the same observations and config
    on both back ends, ATE after SE(3) alignment."""
    obs, imu = _noisy(scene)
    ref = run_vio(obs, imu, scene.calib, scene.noise, scene.init, config)
    res = run_vio(obs, imu, scene.calib, scene.noise, scene.init, dataclasses.replace(config, backend="jax"))
    a, b = _ate(res, scene), _ate(ref, scene)
    assert res.failures == () and ref.failures == ()
    assert abs(a - b) <= rel * b, (a, b)
    # Vision did the work: the IMU alone drifts far more.
    imu_only = run_vio(obs, imu, scene.calib, scene.noise, scene.init, dataclasses.replace(JAX, visual_factors=False))
    assert _ate(imu_only, scene) > 3 * a
    assert any("switched off" in w for w in imu_only.warnings)


def test_frames_without_tracks(scene):
    """A window with no observations at all (half a second with no tracks) is solved on the IMU
    alone and the run goes on, within 1 mm with exact IMU."""
    visible = scene.visible.copy()
    visible[20:30] = False
    blank = dataclasses.replace(scene, visible=visible, track_ids=segment_track_ids(visible))
    res = run_vio(blank.observations(), scene.imu, scene.calib, scene.noise, scene.init, JAX)
    assert res.failures == ()
    assert np.isfinite(res.T_world_imu).all()
    assert _ate(res, scene, "none") < 1e-3


def test_non_finite_solution_is_flagged_and_survived(scene, monkeypatch):
    """A window whose solution comes out non-finite is recorded as a failure, and the estimator
    restarts from the IMU prediction: no NaN reaches the result."""
    from kltnet_jax.vio import _jax_estimator

    real, calls = _jax_estimator._solve, []

    def poisoned(problem, config, adjoint):
        sol = real(problem, config, adjoint)
        calls.append(1)
        if len(calls) == 6:
            sol = sol._replace(states=sol.states._replace(p=sol.states.p * np.nan))
        return sol

    monkeypatch.setattr(_jax_estimator, "_solve", poisoned)
    res = run_vio(scene.observations(), scene.imu, scene.calib, scene.noise, scene.init, JAX)
    assert len(res.failures) == 1
    f = res.failures[0]
    assert f.recovery == "restart" and "non-finite" in f.message and f.keyframe == 6
    assert np.isfinite(res.T_world_imu).all() and np.isfinite(res.frame_T_world_imu).all()
    assert _ate(res, scene, "none") < 1e-3


def test_config_names_the_backend():
    with pytest.raises(ValueError, match="backend"):
        VioConfig(backend="ceres")


def test_window_view_names_every_slot(scene):
    """``VioStream.window``: each real observation slot is a frame's observation of a track, at
    that observation's pixel and W; state slots are the window's keyframes in order."""
    from kltnet_jax.vio import VioStream

    obs = scene.observations()
    stream = VioStream(scene.imu, scene.calib, scene.noise, scene.init, JAX)
    for o in obs[:45]:
        stream.push(o)
    view = stream.window()
    p = view.problem
    real = np.asarray(p.obs_mask)
    assert real.sum() > 100
    frames = view.state_frame[view.state_frame >= 0]
    assert len(frames) == VioConfig().window_keyframes and np.all(np.diff(frames) > 0)
    kf = stream.result().frame_index
    assert set(frames) <= set(kf.tolist())
    for m in np.flatnonzero(real):
        f, t = view.obs_frame[m], view.obs_track[m]
        o = obs[f]
        i = int(np.flatnonzero(o.track_ids == t)[0])
        np.testing.assert_array_equal(np.asarray(p.obs_px[m]), o.uv[i])
        np.testing.assert_array_equal(np.asarray(p.obs_information[m]), o.W[i])
        assert frames[int(p.obs_keyframe[m])] == f
    with pytest.raises(ValueError, match="JAX back end"):
        VioStream(scene.imu, scene.calib, scene.noise, scene.init).window()
