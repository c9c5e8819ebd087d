"""The GTSAM back end on a synthetic scene with exact IMU and exact projections.

With exact data the window's cost is zero at the ground truth, so the estimate can only differ
from it by the discretisation of the IMU integral (midpoint samples at 400 Hz with the rotation
correction of ``_imu.integrate``: micrometres) and by the solver's convergence.  Every other test
perturbs one thing and checks that the estimate moves the way that thing predicts.
"""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np
import pytest

from kltnet_jax.vio import Calibration, VioConfig, VioState, _backend, ate, run_vio
from kltnet_jax.vio._imu import integrate, preintegration_params
from tests.vio._scene import rot_x


def _ate(res, scene, alignment="se3"):
    return ate(res.t_s, res.T_world_imu, scene.frame_t, scene.T_world_imu, alignment=alignment).rmse_m


def test_perfect_data_recovers_ground_truth(scene, perfect_run):
    """Exact tracks + exact IMU: every keyframe within 0.1 mm of ground truth, unaligned.

    Measured: ATE 7e-7 m after SE(3) alignment, 1.6e-6 m without; |bias| <= 3e-7 rad/s (gyro),
    4e-6 m/s^2 (accel); 18 keyframes, 131 landmarks, 972 projection factors.
    """
    res = perfect_run
    kf = res.frame_index
    err = np.linalg.norm(res.T_world_imu[:, :3, 3] - scene.T_world_imu[kf, :3, 3], axis=1)
    assert err.max() < 1e-4, err.max()
    assert _ate(res, scene, "none") < 1e-4
    assert _ate(res, scene, "se3") < 1e-4
    # Orientation, velocity and biases too.
    dR = np.einsum("kji,kjl->kil", res.T_world_imu[:, :3, :3], scene.T_world_imu[kf, :3, :3])
    angle = np.arccos(np.clip((np.trace(dR, axis1=1, axis2=2) - 1) / 2, -1, 1))
    assert angle.max() < 1e-4
    assert np.abs(res.v_world - scene.v_world[kf]).max() < 1e-3
    assert np.abs(res.bias_gyro).max() < 1e-4 and np.abs(res.bias_accel).max() < 1e-3
    # Causal per-frame output: IMU predictions between keyframes are as good.
    ferr = np.linalg.norm(res.frame_T_world_imu[:, :3, 3] - scene.T_world_imu[:, :3, 3], axis=1)
    assert ferr.max() < 1e-4
    # The visual part was actually used, and nothing was thrown away on exact data.
    assert res.num_landmarks > 50 and res.num_projection_factors > 500
    assert res.active_landmarks[-1] > 20
    assert res.num_outliers == 0 and res.num_landmarks_rejected == 0 and res.failures == ()
    assert res.num_imu_factors == len(res.t_s) - 1
    assert res.frame_is_keyframe.sum() == len(res.t_s) and res.frame_is_keyframe[0]


def test_incremental_smoother_agrees(scene, perfect_run):
    """iSAM2's fixed-lag smoother reaches the same estimate on exact data (< 0.1 mm apart)."""
    res = run_vio(
        scene.observations(), scene.imu, scene.calib, scene.noise, scene.init, VioConfig(smoother="incremental")
    )
    assert _ate(res, scene, "none") < 1e-4
    assert np.abs(res.T_world_imu[:, :3, 3] - perfect_run.T_world_imu[:, :3, 3]).max() < 1e-4


def test_imu_integration_is_second_order(scene):
    """IMU-only prediction over 1 s from the true state, 400 Hz samples: < 0.1 mm and 0.1 mm/s
    off (measured 2 um, 15 um/s).  Without the rotation correction of ``integrate`` GTSAM's Euler
    step is first order and misses by 1.0 mm and 1.9 mm/s."""
    params = preintegration_params(scene.noise, 9.81, 1e-4)
    pim = gtsam.PreintegratedCombinedMeasurements(params, gtsam.imuBias.ConstantBias())
    integrate(pim, scene.imu, 0.0, 1.0)
    start = gtsam.NavState(gtsam.Pose3(scene.T_world_imu[0]), scene.v_world[0])
    pred = pim.predict(start, gtsam.imuBias.ConstantBias())
    f = int(np.argmin(np.abs(scene.frame_t - 1.0)))
    assert np.linalg.norm(pred.pose().translation() - scene.T_world_imu[f, :3, 3]) < 1e-4
    assert np.linalg.norm(pred.velocity() - scene.v_world[f]) < 1e-4


def test_wrong_extrinsic_is_worse(scene, perfect_run):
    """``T_imu_cam`` rotated by 5 degrees about the camera x axis: ATE > 1 cm (measured ~9 cm,
    against ~1e-6 m with the true extrinsic)."""
    T = scene.calib.T_imu_cam.copy()
    T[:3, :3] = T[:3, :3] @ rot_x(np.radians(5.0))
    res = run_vio(scene.observations(), scene.imu, Calibration(scene.calib.K, T), scene.noise, scene.init)
    assert _ate(res, scene) > 1e-2
    assert _ate(res, scene) > 1e3 * _ate(perfect_run, scene)


def test_flipped_gravity_is_worse(scene):
    """Gravity ``(0, 0, +9.81)`` instead of ``-z``: the IMU then explains 2 g of acceleration that
    isn't there; ATE > 1 m over 3 s (measured ~23 m)."""
    res = run_vio(scene.observations(), scene.imu, scene.calib, scene.noise, scene.init, VioConfig(gravity=-9.81))
    assert _ate(res, scene) > 1.0


def _drifting_tracks(scene, n_tracks=3, px_per_frame=0.15, axis=0):
    """Observations where the ``n_tracks`` longest tracks drift along image ``axis``."""
    ids = scene.track_ids
    lengths = np.bincount(ids[ids >= 0])
    picks = np.argsort(-lengths, kind="stable")[:n_tracks]
    uv = scene.uv.copy()
    for tid in picks:
        frames, slots = np.nonzero(ids == tid)
        uv[frames, slots, axis] += px_per_frame * np.arange(frames.size)
    return uv, np.isin(ids, picks)


def _change(res, ref):
    return np.linalg.norm(res.T_world_imu[:, :3, 3] - ref.T_world_imu[:, :3, 3], axis=1).max()


def test_weights_scale_the_pull_of_bad_tracks(scene, perfect_run):
    """Three tracks drift by 0.15 px/frame (inconsistent with any static point, and below the
    outlier threshold).  With their W x100 they move the trajectory far more than with W / 100:
    measured 32 cm vs 0.24 mm of maximum position change from the clean run."""
    uv, bad = _drifting_tracks(scene)
    W0 = np.broadcast_to(np.eye(2) / 1.5**2, uv.shape[:2] + (2, 2))
    change = {}
    for s in (100.0, 0.01):
        W = np.where(bad[..., None, None], W0 * s, W0)
        res = run_vio(scene.observations(uv=uv, W=W), scene.imu, scene.calib, scene.noise, scene.init)
        change[s] = _change(res, perfect_run)
    assert change[100.0] > 0.05
    assert change[0.01] < 2e-3
    assert change[100.0] > 30 * change[0.01]


def test_projection_factor_uses_W_as_information_and_the_extrinsic(scene):
    """One factor as ``run_vio`` builds it, at a hand-made state: its residual is the pixel
    error of ``K T_cam_world P`` with ``T_world_cam = T_world_imu @ T_imu_cam``, and its cost is
    ``0.5 e^T W e`` for a full (non-diagonal, anisotropic) ``W`` -- not ``W^-1``, not ``W^T``
    after an axis swap.  The Cauchy kernel leaves a small residual quadratic and bounds a large one."""
    est = _backend._Estimator(scene.imu, scene.calib, scene.noise, VioConfig(robust_kernel="none"))
    T_wi = scene.T_world_imu[10]
    P = scene.points[np.flatnonzero(scene.visible[10])[0]]
    T_cw = np.linalg.inv(T_wi @ scene.calib.T_imu_cam)
    Xc = T_cw[:3, :3] @ P + T_cw[:3, 3]
    uv_true = scene.calib.K[:2, :2] @ (Xc[:2] / Xc[2]) + scene.calib.K[:2, 2]
    e = np.array([0.8, -0.3])  # measured = true + e, GTSAM's residual is projected - measured
    W = np.array([[3.0, 1.2], [1.2, 0.7]])
    values = gtsam.Values()
    values.insert(gtsam.symbol("x", 0), gtsam.Pose3(T_wi))
    values.insert(gtsam.symbol("l", 0), P)
    graph = gtsam.NonlinearFactorGraph()
    est._add_projection(graph, [], 0, 0, uv_true + e, W)
    f = graph.at(0)
    np.testing.assert_allclose(f.unwhitenedError(values), -e, atol=1e-9)
    assert f.error(values) == pytest.approx(0.5 * e @ W @ e, rel=1e-9)
    for k, quadratic in ((1e-3, True), (1e3, False)):
        cauchy = _backend._Estimator(
            scene.imu, scene.calib, scene.noise, VioConfig(robust_kernel="cauchy", robust_threshold_px=1.5)
        )
        g = gtsam.NonlinearFactorGraph()
        cauchy._add_projection(g, [], 0, 0, uv_true + k * e, W)
        plain = 0.5 * k**2 * e @ W @ e
        if quadratic:
            assert g.at(0).error(values) == pytest.approx(plain, rel=1e-6)
        else:
            assert g.at(0).error(values) < 1e-3 * plain


class _FlakySmoother:
    """Delegates to a real smoother and raises after its ``fail_at``-th update, the way GTSAM does
    (the factors are taken in, then the solve throws)."""

    def __init__(self, inner, fail_at: int):
        self.inner, self.fail_at, self.calls = inner, fail_at, 0

    def update(self, *args):
        self.calls += 1
        out = self.inner.update(*args)
        if self.calls == self.fail_at:
            raise RuntimeError("Indeterminate linear system detected while working near variable x7 (test)")
        return out

    def __getattr__(self, name):
        return getattr(self.inner, name)


# Updates per keyframe: 1 for the batch smoother, optimizer_iterations (3) for iSAM2; keyframe 0
# has one.  ``fail_at`` makes keyframe 7's (first) update throw.
@pytest.mark.parametrize("smoother, fail_at, recovery", [("batch", 8, "qr"), ("incremental", 20, "restart")])
def test_gtsam_exceptions_are_reported_and_survived(scene, monkeypatch, smoother, fail_at, recovery):
    """A GTSAM exception mid-run: the batch smoother re-solves with QR, the incremental one
    restarts from the IMU prediction; either way it is reported and the run stays on track
    (exact data: < 1 mm)."""
    real = _backend._make_smoother
    made = []

    def flaky(config):
        made.append(_FlakySmoother(real(config), fail_at=fail_at))
        return made[-1] if len(made) == 1 else made[-1].inner

    monkeypatch.setattr(_backend, "_make_smoother", flaky)
    res = run_vio(scene.observations(), scene.imu, scene.calib, scene.noise, scene.init, VioConfig(smoother=smoother))
    assert [f.recovery for f in res.failures] == [recovery]
    assert "x7" in res.failures[0].message and res.failures[0].keyframe == 7
    assert len(made) == (2 if recovery == "restart" else 1)
    assert len(res.t_s) == np.count_nonzero(res.frame_is_keyframe)
    assert _ate(res, scene, "none") < 1e-3


def test_initial_state_off_the_ground_truth_is_visible(scene, perfect_run):
    """The first state is only a prior: 2 cm off in position, the whole unaligned trajectory
    follows it (ATE ~2 cm), while after SE(3) alignment it is still exact."""
    T0 = scene.init.T_world_imu.copy()
    T0[:3, 3] += [0.02, 0.0, 0.0]
    init = dataclasses.replace(scene.init, T_world_imu=T0)
    res = run_vio(scene.observations(), scene.imu, scene.calib, scene.noise, init)
    assert 0.015 < _ate(res, scene, "none") < 0.025
    assert _ate(res, scene, "se3") < 1e-3


# --- input validation --------------------------------------------------------------------


def test_non_monotonic_frame_times_rejected(scene):
    obs = scene.observations()
    obs[5], obs[6] = obs[6], obs[5]
    with pytest.raises(ValueError, match="non-monotonic timestamps.*frame 6"):
        run_vio(obs, scene.imu, scene.calib, scene.noise, scene.init)


def test_non_monotonic_imu_times_rejected(scene):
    from kltnet_jax.vio import ImuData

    t = scene.imu.t_s.copy()
    t[10] = t[9]
    with pytest.raises(ValueError, match="ImuData.t_s must be strictly increasing.*t_s\\[10\\]"):
        ImuData(t, scene.imu.gyro, scene.imu.accel)


def test_empty_imu_between_frames_rejected(scene):
    from kltnet_jax.vio import ImuData

    keep = (scene.imu.t_s <= 1.0) | (scene.imu.t_s > 1.2)
    imu = ImuData(scene.imu.t_s[keep], scene.imu.gyro[keep], scene.imu.accel[keep])
    with pytest.raises(ValueError, match="empty IMU between frames 20 and 21"):
        run_vio(scene.observations(), imu, scene.calib, scene.noise, scene.init)


def test_imu_not_spanning_the_frames_rejected(scene):
    from kltnet_jax.vio import ImuData

    keep = scene.imu.t_s <= 2.0
    imu = ImuData(scene.imu.t_s[keep], scene.imu.gyro[keep], scene.imu.accel[keep])
    with pytest.raises(ValueError, match="IMU samples span"):
        run_vio(scene.observations(), imu, scene.calib, scene.noise, scene.init)


def test_init_state_at_another_time_rejected(scene):
    init = VioState(0.5, scene.init.T_world_imu, scene.init.v_world)
    with pytest.raises(ValueError, match="init_state.t_s"):
        run_vio(scene.observations(), scene.imu, scene.calib, scene.noise, init)


@pytest.mark.parametrize(
    "W, what",
    [
        (np.array([[1.0, 0.5], [0.0, 1.0]]), "asymmetric"),
        (np.array([[1.0, 2.0], [2.0, 1.0]]), "indefinite"),
        (np.zeros((2, 2)), "zero"),
    ],
)
def test_non_spd_information_rejected(scene, W, what):
    from kltnet_jax.vio import FrameObservations

    o = scene.observations()[3]
    Ws = o.W.copy()
    Ws[2] = W
    with pytest.raises(ValueError, match=f"not symmetric positive definite.*track id {int(o.track_ids[2])}"):
        FrameObservations(o.t_s, o.track_ids, o.uv, Ws)


def test_config_rejects_underdetermined_landmarks():
    with pytest.raises(ValueError, match="landmark_min_observations"):
        VioConfig(landmark_min_observations=1)
    with pytest.raises(ValueError, match="robust_kernel"):
        VioConfig(robust_kernel="tukey")
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="lambda_initial"):
            VioConfig(lambda_initial=bad)


def test_lambda_initial_reaches_the_smoother():
    """The batch smoother's Levenberg-Marquardt starts from ``VioConfig.lambda_initial``."""
    assert _backend._make_smoother(VioConfig()).params().getlambdaInitial() == pytest.approx(0.1)
    assert _backend._make_smoother(VioConfig(lambda_initial=1e-5)).params().getlambdaInitial() == pytest.approx(1e-5)


def test_frames_without_tracks(scene):
    """Half a second with no observations at all (an IMU-only stretch), after which every track
    is new: the run goes through it, and with exact IMU stays within 1 mm."""
    from kltnet_jax.vio import segment_track_ids

    visible = scene.visible.copy()
    visible[20:30] = False
    blank = dataclasses.replace(scene, visible=visible, track_ids=segment_track_ids(visible))
    obs = blank.observations()
    assert all(o.uv.shape == (0, 2) for o in obs[20:30])
    res = run_vio(obs, scene.imu, scene.calib, scene.noise, scene.init)
    assert res.failures == ()
    assert res.frame_is_keyframe[20:30].all()  # fewer shared tracks than keyframe_min_shared_tracks
    assert _ate(res, scene, "none") < 1e-3


# --- streaming ---------------------------------------------------------------------------


def test_stream_gives_run_vios_result_frame_by_frame(scene, perfect_run):
    """VioStream fed the same frames one by one is run_vio: every array equal (the same
    computation in the same order), and a partial result covers the frames pushed so far."""
    from kltnet_jax.vio import VioStream

    obs = scene.observations()
    stream = VioStream(scene.imu, scene.calib, scene.noise, scene.init)
    for o in obs[:10]:
        stream.push(o)
    part = stream.result()
    assert stream.frames == 10 and len(part.frame_t_s) == 10
    for o in obs[10:]:
        stream.push(o)
    res = stream.result()
    for field in dataclasses.fields(res):
        a, b = getattr(res, field.name), getattr(perfect_run, field.name)
        if field.name == "frame_time_s":
            assert a.shape == b.shape
        elif isinstance(a, np.ndarray):
            np.testing.assert_array_equal(a, b, err_msg=field.name)
        else:
            assert a == b, field.name
    np.testing.assert_array_equal(part.frame_T_world_imu, res.frame_T_world_imu[:10])


def test_stream_rejects_a_bad_frame_and_keeps_going(scene):
    """A frame out of order or with no IMU since the previous one is refused when pushed, with
    the frame named; the stream is unchanged and takes the right frame next."""
    from kltnet_jax.vio import ImuData, VioStream

    obs = scene.observations()
    stream = VioStream(scene.imu, scene.calib, scene.noise, scene.init)
    for o in obs[:6]:
        stream.push(o)
    with pytest.raises(ValueError, match="non-monotonic timestamps.*frame 6"):
        stream.push(obs[4])
    with pytest.raises(ValueError, match="frame 6 must be FrameObservations"):
        stream.push(None)
    stream.push(obs[6])
    assert stream.frames == 7
    keep = (scene.imu.t_s <= 1.0) | (scene.imu.t_s > 1.2)
    gap = VioStream(
        ImuData(scene.imu.t_s[keep], scene.imu.gyro[keep], scene.imu.accel[keep]), scene.calib, scene.noise, scene.init
    )
    for o in obs[:21]:
        gap.push(o)
    with pytest.raises(ValueError, match="frame 21: empty IMU"):
        gap.push(obs[21])
    with pytest.raises(ValueError, match="init_state.t_s"):
        VioStream(scene.imu, scene.calib, scene.noise, VioState(0.5, scene.init.T_world_imu, scene.init.v_world)).push(
            obs[0]
        )
    with pytest.raises(ValueError, match="no frame pushed"):
        VioStream(scene.imu, scene.calib, scene.noise, scene.init).result()


def test_warm_up_compiles_what_a_sequence_triangulates(scene, perfect_run):
    """After ``VioStream.warm_up`` a whole sequence compiles no program (every triangulation batch
    shape is ready), and the estimate is the one without the warm-up."""
    import jax

    from kltnet_jax._compile_cache import compile_counts
    from kltnet_jax.vio import VioStream

    jax.clear_caches()  # programs compiled by earlier tests would hide a missing warm-up
    compile_counts()
    stream = VioStream(scene.imu, scene.calib, scene.noise, scene.init)
    stream.warm_up()
    before = compile_counts()["programs"]
    assert before > 0, "the counter must see the warm-up's compilations, or the check below proves nothing"
    for o in scene.observations():
        stream.push(o)
    assert compile_counts()["programs"] == before
    res = stream.result()
    assert res.num_landmarks == perfect_run.num_landmarks
    np.testing.assert_array_equal(res.T_world_imu, perfect_run.T_world_imu)
