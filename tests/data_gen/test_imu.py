"""C2 spline trajectories and the simulated IMU: derivatives, continuity, integration, noise statistics.

No rendering here: trajectories come straight from ``random_path`` and ``rig_trajectory``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from data_gen import camera_path as cp
from data_gen.config import ImuConfig
from data_gen.imu import bias_walk, gravity_vector, imu_truth, simulate_imu, white_noise
from data_gen.presets import preset
from data_gen.spline import rigid_spline, so3_log
from data_gen.storage import config_dict
from data_gen.trajectory import rig_trajectory
from kltnet_jax.geometry import rotation_from_axis_angle

LO, HI = np.full(3, 0.6), np.array([6.0, 6.0, 2.5])
NOISE_FREE = ImuConfig(
    gyro_noise_density=0.0,
    accel_noise_density=0.0,
    gyro_random_walk=0.0,
    accel_random_walk=0.0,
    gyro_bias_sigma=0.0,
    accel_bias_sigma=0.0,
)


def _trajectory(preset_name: str, frames: int, seed: int = 0, imu: ImuConfig = NOISE_FREE):
    camera = preset(preset_name).sequence.camera
    path = cp.random_path(camera, frames, camera.motions[0], LO, HI, np.random.default_rng(seed))
    return path, rig_trajectory(path, imu)


def _skew(w):
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def _project_so3(M):
    U, _, Vt = np.linalg.svd(M)
    return U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt


def integrate_imu(t, gyro, accel, R0, p0, v0, g):
    """Classical RK4 on (R, v, p) with steps of two samples (the middle sample is the RK4 midpoint,
    so no measurement is interpolated); R is projected back onto SO(3) after every step.

    ``dR/dt = R [w]_x``, ``dv/dt = R a + g``, ``dp/dt = v``.  Returns positions at every other sample.
    """
    R, p, v = R0.copy(), p0.copy(), v0.copy()
    out = [p.copy()]
    for k in range(0, len(t) - 2, 2):
        h = t[k + 2] - t[k]
        w = (gyro[k], gyro[k + 1], gyro[k + 1], gyro[k + 2])
        a = (accel[k], accel[k + 1], accel[k + 1], accel[k + 2])
        kR, kv, kp = [], [], []
        Ri, vi = R, v
        for stage, frac in enumerate((0.0, 0.5, 0.5, 1.0)):
            if stage:
                Ri, vi = R + frac * h * kR[-1], v + frac * h * kv[-1]
            kR.append(Ri @ _skew(w[stage]))
            kv.append(Ri @ a[stage] + g)
            kp.append(vi)
        R = _project_so3(R + h / 6 * (kR[0] + 2 * kR[1] + 2 * kR[2] + kR[3]))
        p = p + h / 6 * (kp[0] + 2 * kp[1] + 2 * kp[2] + kp[3])
        v = v + h / 6 * (kv[0] + 2 * kv[1] + 2 * kv[2] + kv[3])
        out.append(p.copy())
    return np.asarray(out)


def test_resting_imu_reads_gravity_on_its_up_axis():
    """A motionless IMU measures the specific force -g = (0, 0, +9.81) rotated into its frame."""
    for rotvec in ([0.0, 0.0, 0.0], [0.3, -1.2, 2.0]):
        R = rotation_from_axis_angle(np.asarray(rotvec))
        spline = rigid_spline(0.0, 0.1, np.tile(R, (6, 1, 1)), np.tile([1.0, 2.0, 1.5], (6, 1)))
        gyro, accel = imu_truth(spline, np.linspace(0, 0.3, 7), gravity_vector(ImuConfig()))
        np.testing.assert_allclose(gyro, 0.0, atol=1e-15)
        np.testing.assert_allclose(accel, np.tile(R.T @ [0.0, 0.0, 9.81], (7, 1)), atol=1e-12)
    # Rotated back to the world, the reading is "up" at 9.81.
    np.testing.assert_allclose(
        imu_truth(spline, np.zeros(1), gravity_vector(ImuConfig()))[1] @ R.T, [[0, 0, 9.81]], atol=1e-12
    )


@pytest.mark.parametrize("name", ["vio", "vio_fast"])
def test_analytic_rates_match_finite_differences_of_the_poses(name):
    """Central differences of the spline's own poses: ``omega = Log(R(t-h)^T R(t+h)) / 2h`` and
    ``a = (p(t+h) - 2 p(t) + p(t-h)) / h^2`` (errors O(h^2) plus rounding ~eps |p| / h^2)."""
    _, traj = _trajectory(name, 80, seed=3)
    t = np.random.default_rng(0).uniform(0.01, traj.spline.t_end - 0.01, 200)
    h = 1e-4
    s = traj.spline.evaluate(t)
    Rm, Rp = traj.spline.evaluate(t - h).R_world_body, traj.spline.evaluate(t + h).R_world_body
    omega_fd = so3_log(np.einsum("nji,njk->nik", Rm, Rp)) / (2 * h)
    pm, pp = traj.spline.evaluate(t - h).p_world, traj.spline.evaluate(t + h).p_world
    scale_w = np.abs(s.omega_body).max()
    np.testing.assert_allclose(s.omega_body, omega_fd, atol=1e-6 * scale_w)
    np.testing.assert_allclose(s.v_world, (pp - pm) / (2 * h), atol=1e-6)
    np.testing.assert_allclose(s.a_world, (pp - 2 * s.p_world + pm) / h**2, atol=1e-4)
    # The IMU model on top: accel = R^T (a - g) with a from the poses, gyro = omega.
    gyro, accel = imu_truth(traj.spline, t, gravity_vector(NOISE_FREE))
    a_fd = (pp - 2 * s.p_world + pm) / h**2 - gravity_vector(NOISE_FREE)
    np.testing.assert_allclose(accel, np.einsum("nji,nj->ni", s.R_world_body, a_fd), atol=1e-4)
    np.testing.assert_allclose(gyro, omega_fd, atol=1e-6 * scale_w)
    assert scale_w > 0.5  # the trajectory does turn, so the check has teeth


def _max_second_difference_jump(positions_at, knots, h):
    """Largest change between consecutive second differences of ``positions_at`` around ``knots``."""
    jumps = []
    for tk in knots:
        t = tk + h * np.arange(-6, 7)
        p = positions_at(t)
        sd = (p[2:] - 2 * p[1:-1] + p[:-2]) / h**2
        jumps.append(np.linalg.norm(np.diff(sd, axis=0), axis=1).max())
    return max(jumps)


def test_spline_is_c2_where_the_camera_path_is_not():
    """Second differences (discrete accelerations) change by O(h * jerk) across knots of a C2
    curve, but by the full velocity jump / h at a kink: the dense-path CameraPath has kinks at
    every frame (its per-frame speeds), so the same check fails there."""
    path, traj = _trajectory("vio", 120, seed=1)
    h = 1e-3
    knots = traj.spline.t0 + traj.spline.dt * np.arange(1, traj.spline.segments)
    spline_jump = _max_second_difference_jump(lambda t: traj.spline.evaluate(t).p_world, knots, h)
    frame_s = traj.camera_period_ns * 1e-9
    inner = knots[knots < (path.frames - 2) * frame_s]
    path_jump = _max_second_difference_jump(lambda t: path.positions(t / frame_s), inner, h)
    jerk = np.abs(np.diff(traj.spline.evaluate(knots).a_world, axis=0)).max() / traj.spline.dt
    assert spline_jump < 10 * jerk * h  # continuous acceleration: only the O(h) jerk term remains
    assert path_jump > 100 * spline_jump


def test_spline_keeps_the_camera_paths_motion():
    """The spline through the path's poses (one control pose per frame at 20 Hz) stays within a few
    millimetres and a fraction of a degree of it, and turns and travels as fast per frame."""
    for name in ("vio", "vio_fast"):
        path, traj = _trajectory(name, 200, seed=2)
        tau = np.arange(200.0)
        Tp, Ts = path.poses(tau), traj.poses(tau)
        assert np.linalg.norm(Tp[:, :3, 3] - Ts[:, :3, 3], axis=1).max() < 5e-3
        rel = np.einsum("nji,njk->nik", Tp[:, :3, :3], Ts[:, :3, :3])
        assert np.rad2deg(np.linalg.norm(so3_log(rel), axis=1)).max() < 1.0
        turn = lambda T: np.linalg.norm(so3_log(np.einsum("nji,njk->nik", T[:-1, :3, :3], T[1:, :3, :3])), axis=1)
        assert abs(turn(Ts).mean() / turn(Tp).mean() - 1) < 0.03
        step = lambda T: np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)
        assert abs(step(Ts).mean() / step(Tp).mean() - 1) < 0.03


def test_noise_free_imu_integrates_back_to_the_trajectory():
    """RK4 dead reckoning of 20 s of noise-free 200 Hz IMU from the true initial (R, p, v) follows
    the ground truth: measured max position error 2.8e-7 m ('vio') and 4.1e-6 m ('vio_fast', with
    rotation bursts) over 19.95 s; the bound is 1 cm.  With gravity's sign flipped the same
    integration ends 3.9 km off (2 g t^2 / 2), so the accelerometer's sign convention is tested."""
    for name in ("vio", "vio_fast"):
        _, traj = _trajectory(name, 400, seed=4)
        t_ns = traj.imu_times_ns()
        assert t_ns[-1] == 19_950_000_000 and len(t_ns) == 3991
        imu = simulate_imu(traj.spline, t_ns, NOISE_FREE, np.random.default_rng(0))
        t = t_ns * 1e-9
        gt = traj.spline.evaluate(t)
        R0, p0, v0 = gt.R_world_body[0], gt.p_world[0], gt.v_world[0]
        g = gravity_vector(NOISE_FREE)
        p = integrate_imu(t, imu.gyro, imu.accel, R0, p0, v0, g)
        err = np.linalg.norm(p - gt.p_world[::2][: len(p)], axis=1).max()
        assert err < 0.01, (name, err)
        flipped = integrate_imu(t, imu.gyro, imu.accel, R0, p0, v0, -g)
        assert np.linalg.norm(flipped - gt.p_world[::2][: len(p)], axis=1).max() > 100.0


def test_white_noise_and_bias_walk_statistics():
    """Discrete white noise has std ``density sqrt(rate)``; bias increments have variance
    ``walk^2 / rate``.  With n = 600k draws per quantity the relative sampling error of a variance is
    sqrt(2/n) = 0.18 %, so 1.5 % is a > 8-sigma bound (and a density/rate mix-up is off by 200x)."""
    rng = np.random.default_rng(7)
    cfg = ImuConfig()
    n = 200_000
    w = white_noise(n, cfg.rate_hz, cfg.gyro_noise_density, rng)
    assert abs(w.std() / (cfg.gyro_noise_density * np.sqrt(cfg.rate_hz)) - 1) < 0.015
    w = white_noise(n, cfg.rate_hz, cfg.accel_noise_density, rng)
    assert abs(w.std() / (cfg.accel_noise_density * np.sqrt(cfg.rate_hz)) - 1) < 0.015
    for walk, sigma0 in ((cfg.gyro_random_walk, cfg.gyro_bias_sigma), (cfg.accel_random_walk, cfg.accel_bias_sigma)):
        b = bias_walk(n, cfg.rate_hz, walk, sigma0, rng)
        assert abs(np.diff(b, axis=0).var() / (walk**2 / cfg.rate_hz) - 1) < 0.015
    starts = np.stack([bias_walk(2, cfg.rate_hz, 0.0, cfg.accel_bias_sigma, rng)[0] for _ in range(4000)])
    assert abs(starts.std() / cfg.accel_bias_sigma - 1) < 0.05  # 12k draws: 0.65 % std error


def test_simulated_measurements_are_truth_plus_bias_plus_noise():
    _, traj = _trajectory("vio", 40, seed=5)
    t_ns = traj.imu_times_ns()
    cfg = ImuConfig()
    imu = simulate_imu(traj.spline, t_ns, cfg, np.random.default_rng(1))
    gyro, accel = imu_truth(traj.spline, t_ns * 1e-9, gravity_vector(cfg))
    n_g, n_a = imu.gyro - gyro - imu.bias_gyro, imu.accel - accel - imu.bias_accel
    assert 0.5 < n_g.std() / (cfg.gyro_noise_density * np.sqrt(cfg.rate_hz)) < 1.5
    assert 0.5 < n_a.std() / (cfg.accel_noise_density * np.sqrt(cfg.rate_hz)) < 1.5
    assert np.abs(imu.bias_gyro[0]).max() > 0 and not np.allclose(imu.bias_accel[0], imu.bias_accel[-1])
    again = simulate_imu(traj.spline, t_ns, cfg, np.random.default_rng(1))
    np.testing.assert_array_equal(again.gyro, imu.gyro)
    quiet = simulate_imu(traj.spline, t_ns, NOISE_FREE, np.random.default_rng(1))
    np.testing.assert_array_equal(quiet.gyro, gyro)
    np.testing.assert_array_equal(quiet.accel, accel)


def test_timestamps_are_exact_nanoseconds_and_knots_hit_the_frames():
    _, traj = _trajectory("vio", 21, imu=dataclasses.replace(NOISE_FREE, camera_rate_hz=30.0, rate_hz=400.0))
    assert traj.camera_period_ns == 33_333_333 and traj.imu_period_ns == 2_500_000
    assert traj.camera_times_ns()[-1] == 20 * 33_333_333 and traj.imu_times_ns()[-1] <= traj.duration_ns
    assert abs(traj.spline.t_end - traj.duration_ns * 1e-9) < 1e-12
    np.testing.assert_allclose(traj.poses(np.arange(21.0)), traj.T_world_cam(traj.camera_times_ns() * 1e-9), atol=1e-12)


def test_presets_without_imu_keep_their_manifest_config():
    """The IMU and the new motion limits are left out of the manifest while unset, so datasets made
    before they existed still resume (their files were also compared byte for byte, once, against
    a checkout without this change: debug, train_mix and eval_fast, identical)."""
    for name in ("train", "train_mix", "eval", "eval_fast", "lowtex", "train_lowtex", "debug"):
        d = config_dict(preset(name))
        assert "imu" not in d["sequence"] and "max_accel" not in d["sequence"]["camera"]
    assert config_dict(preset("vio"))["sequence"]["imu"]["rate_hz"] == 200.0
