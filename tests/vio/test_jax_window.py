"""One visual-inertial window solved by the JAX back end and by GTSAM's Levenberg-Marquardt from
the same initial values, with the same factors (float64)."""

from __future__ import annotations

import gtsam
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from gtsam.symbol_shorthand import B, L, V, X

from kltnet_jax.vio import ImuNoise
from kltnet_jax.vio._imu import preintegration_params
from kltnet_jax.vio.jax_backend import (
    PreintegrationNoise,
    WindowProblem,
    WindowSolverConfig,
    WindowStates,
    predict,
    preintegrate,
    solve_window,
    window_cost,
)

GRAVITY = np.array([0.0, 0.0, -9.81])
K_CAL = np.array([458.0, 457.0, 0.0, 367.0, 248.0])
SIZE = (752, 480)
# Camera looking along the body's x axis (z_cam = x_body), as on a forward-facing rig.
R_BC = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
T_BC = np.array([0.05, -0.02, 0.01])


def _synthetic(rng, K=6, n_landmarks=40, M=None, outliers=3, kernel_px=1.5):
    """A window along a simulated motion: IMU between keyframes (noisy), landmarks seen from every
    keyframe that has them in view (noisy pixels, a few gross outliers), initial values perturbed
    from the truth.  Returns the JAX problem, the same graph and values for GTSAM, and the truth."""
    noise = ImuNoise()
    pnoise = PreintegrationNoise.from_imu_noise(noise, 1e-4)
    b_true = np.array([0.05, -0.03, 0.08, 0.004, -0.002, 0.003])
    b_hat = np.zeros(6)
    R = [np.eye(3)]
    p, v = [np.zeros(3)], [np.array([0.4, 0.1, 0.0])]
    pims_j, pims_g = [], []
    params = preintegration_params(noise, 9.81, 1e-4)
    n, dt = 40, 0.005  # 0.2 s between keyframes at 200 Hz
    for _ in range(K - 1):
        t = np.arange(n) * dt
        gyro = np.array([0.1, -0.2, 0.3]) + 0.2 * np.sin(3 * t)[:, None] * np.array([1.0, 0.5, -0.3])
        accel_true = np.array([0.3, 0.1, 9.81]) + 0.3 * np.cos(2 * t)[:, None] * np.array([0.2, 1.0, 0.1])
        # The truth follows the noiseless measurements at the true bias; the factors see noisy ones.
        exact = preintegrate(accel_true + b_true[:3], gyro + b_true[3:], np.full(n, dt), b_true, pnoise)
        Rj, pj, vj = predict(exact, R[-1], p[-1], v[-1], b_true, GRAVITY)
        R.append(np.asarray(Rj))
        p.append(np.asarray(pj))
        v.append(np.asarray(vj))
        a_m = accel_true + b_true[:3] + rng.normal(0, noise.accel_noise_density / np.sqrt(dt), (n, 3))
        w_m = gyro + b_true[3:] + rng.normal(0, noise.gyro_noise_density / np.sqrt(dt), (n, 3))
        pims_j.append(preintegrate(a_m, w_m, np.full(n, dt), b_hat, pnoise))
        pim = gtsam.PreintegratedCombinedMeasurements(params, gtsam.imuBias.ConstantBias(b_hat[:3], b_hat[3:]))
        for a, w in zip(a_m, w_m):
            pim.integrateMeasurement(a, w, dt)
        pims_g.append(pim)
    R, p, v = np.stack(R), np.stack(p), np.stack(v)

    # Landmarks in front of keyframe 0's camera.
    Rc0, tc0 = R[0] @ R_BC, R[0] @ T_BC + p[0]
    uv = rng.uniform([40, 40], [SIZE[0] - 40, SIZE[1] - 40], (n_landmarks, 2))
    depth = rng.uniform(2.0, 6.0, n_landmarks)
    rays = np.stack([(uv[:, 0] - K_CAL[3]) / K_CAL[0], (uv[:, 1] - K_CAL[4]) / K_CAL[1], np.ones(n_landmarks)], -1)
    pts = (rays * depth[:, None]) @ Rc0.T + tc0
    obs = []
    for k in range(K):
        Rc, tc = R[k] @ R_BC, R[k] @ T_BC + p[k]
        Xc = (pts - tc) @ Rc
        z = np.stack([K_CAL[0] * Xc[:, 0] / Xc[:, 2] + K_CAL[3], K_CAL[1] * Xc[:, 1] / Xc[:, 2] + K_CAL[4]], -1)
        for li in range(n_landmarks):
            if Xc[li, 2] > 0.5 and 0 <= z[li, 0] < SIZE[0] and 0 <= z[li, 1] < SIZE[1]:
                obs.append((k, li, z[li] + rng.normal(0, 0.7, 2)))
    for i in rng.choice(len(obs), outliers, replace=False):
        obs[i] = (obs[i][0], obs[i][1], obs[i][2] + rng.choice([-1, 1], 2) * rng.uniform(8, 20, 2))
    M = M or len(obs) + 7  # spare, masked slots
    A = rng.normal(size=(len(obs), 2, 2)) * 0.3
    Wpx = np.einsum("mij,mkj->mik", A, A) + np.eye(2) / 0.7**2
    kk = kernel_px * np.sqrt(np.trace(Wpx, axis1=1, axis2=2) / 2)

    # Initial values: the truth perturbed.
    R0 = np.stack([r @ gtsam.Rot3.Expmap(rng.normal(0, 0.01, 3)).matrix() for r in R])
    p0, v0 = p + rng.normal(0, 0.03, p.shape), v + rng.normal(0, 0.05, v.shape)
    b0 = np.tile(b_hat, (K, 1))
    X0 = pts + rng.normal(0, 0.1, pts.shape)
    prior_sig = np.array([1e-3] * 3 + [1e-2] * 3)
    lm_sigma = 100.0

    pad = M - len(obs)
    stack = lambda xs, extra: np.concatenate([np.asarray(xs), np.zeros((pad,) + np.shape(extra))])  # noqa: E731
    problem = WindowProblem(
        states=WindowStates(*(jnp.asarray(a) for a in (R0, p0, v0, b0))),
        landmarks=jnp.asarray(X0),
        landmark_mask=jnp.ones(n_landmarks, bool),
        pims=jax.tree.map(lambda *a: jnp.stack(a), *pims_j),
        prior_R=jnp.asarray(R[0]),
        prior_p=jnp.asarray(p[0]),
        prior_pose_information=jnp.asarray(np.diag(prior_sig**-2.0)),
        prior_v=jnp.asarray(v[0]),
        prior_v_information=jnp.asarray(np.eye(3) / 0.1**2),
        prior_b=jnp.asarray(b_hat),
        prior_b_information=jnp.asarray(np.diag(np.array([0.1] * 3 + [0.01] * 3) ** -2.0)),
        landmark_prior=jnp.asarray(X0),
        landmark_prior_information=jnp.asarray(np.tile(np.eye(3) / lm_sigma**2, (n_landmarks, 1, 1))),
        obs_keyframe=jnp.asarray(stack([o[0] for o in obs], 0).astype(np.int32)),
        obs_landmark=jnp.asarray(stack([o[1] for o in obs], 0).astype(np.int32)),
        obs_px=jnp.asarray(stack([o[2] for o in obs], np.zeros(2))),
        obs_information=jnp.asarray(np.concatenate([Wpx, np.tile(np.eye(2), (pad, 1, 1))])),
        obs_kernel_k=jnp.asarray(np.concatenate([kk, np.ones(pad)])),
        obs_mask=jnp.asarray(np.arange(M) < len(obs)),
        R_body_cam=jnp.asarray(R_BC),
        t_body_cam=jnp.asarray(T_BC),
        K=jnp.asarray(K_CAL),
        gravity=jnp.asarray(GRAVITY),
    )

    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    graph.add(
        gtsam.PriorFactorPose3(X(0), gtsam.Pose3(gtsam.Rot3(R[0]), p[0]), gtsam.noiseModel.Diagonal.Sigmas(prior_sig))
    )
    graph.add(gtsam.PriorFactorVector(V(0), v[0], gtsam.noiseModel.Isotropic.Sigma(3, 0.1)))
    graph.add(
        gtsam.PriorFactorConstantBias(
            B(0),
            gtsam.imuBias.ConstantBias(b_hat[:3], b_hat[3:]),
            gtsam.noiseModel.Diagonal.Sigmas(np.array([0.1] * 3 + [0.01] * 3)),
        )
    )
    for k in range(K):
        values.insert(X(k), gtsam.Pose3(gtsam.Rot3(R0[k]), p0[k]))
        values.insert(V(k), v0[k])
        values.insert(B(k), gtsam.imuBias.ConstantBias(b0[k, :3], b0[k, 3:]))
    for k, pim in enumerate(pims_g):
        graph.add(gtsam.CombinedImuFactor(X(k), V(k), X(k + 1), V(k + 1), B(k), B(k + 1), pim))
    cal = gtsam.Cal3_S2(*K_CAL)
    body = gtsam.Pose3(gtsam.Rot3(R_BC), T_BC)
    for (k, li, z), W, kv in zip(obs, Wpx, kk):
        model = gtsam.noiseModel.Robust.Create(
            gtsam.noiseModel.mEstimator.Cauchy.Create(float(kv)), gtsam.noiseModel.Gaussian.Information(W)
        )
        graph.add(gtsam.GenericProjectionFactorCal3_S2(z, model, X(k), L(li), cal, body))
    for li in range(n_landmarks):
        values.insert(L(li), X0[li])
        graph.add(gtsam.PriorFactorPoint3(L(li), X0[li], gtsam.noiseModel.Isotropic.Sigma(3, lm_sigma)))
    return problem, graph, values, (R, p, v)


def _gtsam_solve(graph, values):
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-14)
    params.setAbsoluteErrorTol(1e-14)
    params.setMaxIterations(200)
    return gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()


def test_initial_cost_equals_gtsam(x64, rng):
    problem, graph, values, _ = _synthetic(rng)
    ours = float(window_cost(problem, problem.states, problem.landmarks, "cauchy"))
    assert ours == pytest.approx(graph.error(values), rel=1e-9)


def test_one_window_reaches_gtsams_optimum(x64, rng):
    problem, graph, values, truth = _synthetic(rng)
    sol = jax.jit(solve_window, static_argnums=1)(problem, WindowSolverConfig(kernel="cauchy"))
    ref = _gtsam_solve(graph, values)
    assert bool(sol.converged)
    assert float(sol.cost) == pytest.approx(graph.error(ref), rel=1e-6)
    assert float(sol.cost) < 0.01 * float(sol.initial_cost)
    K = problem.states.R.shape[0]
    for k in range(K):
        pose = ref.atPose3(X(k))
        assert np.linalg.norm(np.asarray(sol.states.p[k]) - pose.translation()) < 1e-3
        dR = gtsam.Rot3(np.asarray(sol.states.R[k]).T @ pose.rotation().matrix())
        assert np.degrees(np.linalg.norm(gtsam.Rot3.Logmap(dR))) < 0.01
        np.testing.assert_allclose(np.asarray(sol.states.v[k]), ref.atVector(V(k)), atol=1e-3)
    # Both found the truth's neighbourhood, not only each other.
    assert np.max(np.linalg.norm(np.asarray(sol.states.p) - truth[1], axis=1)) < 0.05


def _pose_loss(sol, truth_p):
    return jnp.sum((sol.states.p - truth_p) ** 2) + jnp.sum(sol.states.R[:, :, 0] * jnp.arange(3.0)[None, :])


@pytest.fixture(scope="module")
def window64():
    with jax.enable_x64(True):
        return _synthetic(np.random.default_rng(5), K=3, n_landmarks=12)


@pytest.mark.parametrize("adjoint", ["implicit", "unrolled"])
def test_gradients_in_w_and_pixels_equal_finite_differences(x64, window64, adjoint):
    """The gradient of a pose loss with respect to every observation's W and pixel position,
    against central differences of the solved window (converged: both adjoints differentiate the
    optimum here)."""
    problem, _, _, truth = window64
    config = WindowSolverConfig(max_iterations=60)
    truth_p = jnp.asarray(truth[1])

    def loss(info, px, adj):
        return _pose_loss(solve_window(problem._replace(obs_information=info, obs_px=px), config, adj), truth_p)

    value_and_grad = jax.jit(jax.value_and_grad(lambda i, x: loss(i, x, adjoint), argnums=(0, 1)))
    f = jax.jit(lambda i, x: loss(i, x, None))  # the converged solution itself, no adjoint
    _, (g_info, g_px) = value_and_grad(problem.obs_information, problem.obs_px)
    assert float(jnp.abs(g_info).max()) > 0 and float(jnp.abs(g_px).max()) > 0
    rng = np.random.default_rng(0)
    mask = np.asarray(problem.obs_mask)[:, None]
    for _ in range(2):
        d_info = rng.normal(size=g_info.shape)
        d_info = jnp.asarray(0.5 * (d_info + np.swapaxes(d_info, 1, 2)) * mask[:, :, None])
        d_px = jnp.asarray(rng.normal(size=g_px.shape) * mask)
        eps = 1e-4
        fd = (
            f(problem.obs_information + eps * d_info, problem.obs_px + eps * d_px)
            - f(problem.obs_information - eps * d_info, problem.obs_px - eps * d_px)
        ) / (2 * eps)
        g = jnp.sum(g_info * d_info) + jnp.sum(g_px * d_px)
        assert float(g) == pytest.approx(float(fd), rel=1e-4, abs=1e-9)


def test_what_each_adjoint_sees_of_a_global_scale(x64, window64):
    """Scaling every factor's information (and the kernels with it) scales the graph error and
    moves no optimum: at convergence the implicit adjoint gives it zero gradient, up to how far the
    solver stopped from the exact optimum.  Three unrolled iterations are not at the optimum, and
    Levenberg-Marquardt's damping is not scale-invariant: the unrolled adjoint sees the scale there.
    Scaling only the visual W against the rest moves the optimum, and the implicit adjoint sees it."""
    problem, _, _, truth = window64
    truth_p = jnp.asarray(truth[1])

    def scaled(c_vis, c_rest):
        return problem._replace(
            obs_information=c_vis * problem.obs_information,
            obs_kernel_k=jnp.sqrt(c_vis) * problem.obs_kernel_k,
            pims=problem.pims._replace(cov=problem.pims.cov / c_rest),
            prior_pose_information=c_rest * problem.prior_pose_information,
            prior_v_information=c_rest * problem.prior_v_information,
            prior_b_information=c_rest * problem.prior_b_information,
            landmark_prior_information=c_rest * problem.landmark_prior_information,
        )

    def grads(adjoint, iterations):
        cfg = WindowSolverConfig(max_iterations=iterations)
        loss = lambda cv, cr: _pose_loss(solve_window(scaled(cv, cr), cfg, adjoint), truth_p)  # noqa: E731
        return [float(g) for g in jax.jit(jax.grad(loss, argnums=(0, 1)))(1.0, 1.0)]

    vis, rest = grads("implicit", 60)
    assert abs(vis) > 1e-6
    assert abs(vis + rest) < 1e-4 * abs(vis)
    vis3, rest3 = grads("unrolled", 3)
    assert abs(vis3 + rest3) > 1e-6


def test_unknown_adjoint_is_refused(window64):
    with pytest.raises(ValueError, match="adjoint"):
        solve_window(window64[0], WindowSolverConfig(), "backprop")


def test_one_program_for_windows_of_different_content(x64):
    """Two windows of the same capacity but different motion, landmarks and numbers of real
    observations: one compilation solves both."""
    a = _synthetic(np.random.default_rng(11), K=3, n_landmarks=12, M=80)[0]
    b = _synthetic(np.random.default_rng(12), K=3, n_landmarks=12, M=80)[0]
    b = b._replace(obs_mask=b.obs_mask.at[:5].set(False))  # five observations fewer
    solve = jax.jit(solve_window, static_argnums=(1, 2))
    config = WindowSolverConfig(max_iterations=60)
    sa = solve(a, config, None)
    compiled = solve._cache_size()  # jit wrappers of one function share their cache
    sb = solve(b, config, None)
    assert solve._cache_size() == compiled
    assert float(jnp.abs(sa.states.p - sb.states.p).max()) > 1e-3
    assert bool(sa.converged) and bool(sb.converged)


def test_compact_drops_empty_slots_and_keeps_the_optimum(x64, window64):
    """Seven spare observation slots at the end go; the graph error, and so the optimum, is the
    same."""
    from kltnet_jax.vio.jax_backend import compact

    problem = window64[0]
    small = compact(problem)
    n = int(problem.obs_mask.sum())
    assert small.obs_px.shape[0] == n < problem.obs_px.shape[0]
    assert small.landmarks.shape == problem.landmarks.shape  # every landmark slot is real here
    cost = jax.jit(window_cost, static_argnums=3)
    for p in (problem, small):
        assert float(cost(p, p.states, p.landmarks, "cauchy")) > 0
    np.testing.assert_allclose(
        float(cost(small, small.states, small.landmarks, "cauchy")),
        float(cost(problem, problem.states, problem.landmarks, "cauchy")),
        rtol=1e-13,
    )
    holes = problem._replace(obs_mask=problem.obs_mask.at[0].set(False))
    with pytest.raises(ValueError, match="must come first"):
        compact(holes)
