"""The sliding-window estimator on the JAX back end (``VioConfig(backend="jax")``).

The window's bookkeeping is the GTSAM estimator's (:class:`kltnet_jax.vio._backend._Estimator`:
keyframes, pending tracks, landmark initialisation by triangulation or at a default depth,
outlier gating); what differs is what holds the factors and what solves them:

- The IMU between keyframes is preintegrated by :func:`kltnet_jax.vio.jax_backend.preintegrate`
  from the same midpoint pieces GTSAM integrates (``_imu.integration_pieces``), at the previous
  keyframe's bias estimate.
- Each keyframe's window (``window_keyframes + 1`` states at most: the new keyframe joins before
  the oldest leaves, as in GTSAM's fixed-lag smoother) is one :class:`WindowProblem` of static
  capacity (states, landmarks and observations padded with masks; the landmark and observation
  capacities grow by doubling), solved by :func:`solve_window` in float64 with GTSAM's
  Levenberg-Marquardt settings (``optimizer_iterations`` accepted steps from ``lambda_initial``,
  lambda bounded by 1e5, ``error_tolerance``).  One compiled program serves every window of a
  capacity.
- When the window is full, the oldest state leaves by :func:`marginalise_oldest`, together with
  every landmark it saw: their factors become one dense Gaussian prior on the remaining states
  (VINS-Mono's marginalisation; GTSAM keeps those landmarks, in a dense marginal on them).  A
  track whose landmark left goes on as a new landmark at the old one's position, with the weak
  landmark prior and only its later views, so nothing is counted twice.
- A solve that leaves a non-finite state (an ill-posed window) is recorded in
  :attr:`VioResult.failures` with ``recovery="restart"``, and the estimator restarts from the IMU
  prediction at that keyframe, as the GTSAM back end does after an exception.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ._backend import _Estimator, _Projection
from ._config import VioConfig
from ._imu import integration_pieces
from ._result import VioFailure
from ._types import Calibration, FrameObservations, ImuData, ImuNoise, VioState
from .jax_backend import (
    LinearPrior,
    PreintegrationNoise,
    WindowProblem,
    WindowSolverConfig,
    WindowStates,
    marginalise_oldest,
    predict,
    preintegrate,
    solve_window,
)
from .jax_backend._preintegration import Preintegrated

# GTSAM's LevenbergMarquardtParams defaults, which the GTSAM back end keeps.
_LAMBDA_UPPER_BOUND = 1e5

_solve = jax.jit(solve_window, static_argnums=(1, 2))
_marginalise = jax.jit(marginalise_oldest, static_argnums=(3,))
_preintegrate = jax.jit(preintegrate, static_argnums=(4,))


def _capacity(n: int, minimum: int) -> int:
    return max(minimum, 1 << max(n - 1, 0).bit_length())


@dataclasses.dataclass(kw_only=True)
class _JaxProjection(_Projection):
    W: np.ndarray


class JaxEstimator(_Estimator):
    """:class:`_Estimator` with the window held as arrays and solved in JAX (module docstring)."""

    def __init__(self, imu: ImuData, calib: Calibration, noise: ImuNoise, config: VioConfig):
        self.pnoise = PreintegrationNoise.from_imu_noise(noise, config.imu_integration_sigma)
        self.solver = WindowSolverConfig(
            kernel=config.robust_kernel,
            max_iterations=config.optimizer_iterations,
            lambda_initial=config.lambda_initial,
            lambda_factor=10.0,
            lambda_max=_LAMBDA_UPPER_BOUND,
            relative_tolerance=config.error_tolerance,
            absolute_tolerance=config.error_tolerance,
        )
        self.K_vec = np.array([calib.K[0, 0], calib.K[1, 1], calib.K[0, 1], calib.K[0, 2], calib.K[1, 2]])
        self.gravity = np.array([0.0, 0.0, -config.gravity])
        self.capacity = (128, 1024)  # landmarks, observations; doubled when a window needs more
        self.solves = 0
        super().__init__(imu, calib, noise, config)

    # --- window state --------------------------------------------------------------------
    def _reset(self) -> None:
        self.window: list[int] = []
        self.pim: dict[int, Preintegrated] = {}  # keyframe j -> IMU factor (j - 1, j)
        self.prior: tuple | None = None  # (R, p, v, b, information 15x15) on window[0]
        self.marginal: LinearPrior | None = None  # what marginalised states and landmarks left
        self.lm_prior: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.alive_kfs: set[int] = set()
        self.points: dict[int, np.ndarray] = {}
        self.track_landmark: dict[int, int] = {}
        self.pending: dict[int, list[tuple[int, np.ndarray, np.ndarray]]] = {}
        self.projections: list[_Projection] = []
        self.to_remove: list[_Projection] = []

    def _add_priors(self, graph, values, stamps, kf: int, state: VioState) -> None:
        c = self.config
        sig = np.r_[
            np.full(3, c.prior_rotation_sigma_rad),
            np.full(3, c.prior_position_sigma_m),
            np.full(3, c.prior_velocity_sigma_mps),
            np.full(3, c.prior_accel_bias_sigma),
            np.full(3, c.prior_gyro_bias_sigma),
        ]
        T = np.asarray(state.T_world_imu, np.float64)
        b = np.r_[state.bias_accel, state.bias_gyro].astype(np.float64)
        self.prior = (T[:3, :3], T[:3, 3], np.asarray(state.v_world, np.float64), b, np.diag(sig**-2.0))

    def _add_projection(self, graph, new: list, kf: int, lm: int, uv: np.ndarray, W_px: np.ndarray) -> None:
        self.projections.append(_JaxProjection(kf, lm, np.asarray(uv, np.float64), W=np.asarray(W_px, np.float64)))
        self.counts["projections"] += 1

    def _new_landmark(self, graph, values, stamps, new: list, kf: int, tid: int, point: np.ndarray, prior) -> None:
        lm = self.next_landmark
        self.next_landmark += 1
        point = np.array(point, np.float64)
        sigma = np.asarray(prior.sigmas(), np.float64)  # the GTSAM back end's prior noise model
        self.lm_prior[lm] = (point.copy(), np.diag(sigma**-2.0))
        for j, u, W in self.pending[tid]:
            self._add_projection(graph, new, j, lm, u, W)
        self.points[lm] = point
        self.track_landmark[tid] = lm
        del self.pending[tid]
        self.counts["landmarks"] += 1

    # --- the window as arrays ------------------------------------------------------------
    def _problem(self) -> tuple[WindowProblem, list[int]]:
        n_states = self.config.window_keyframes + 1
        lms = sorted(self.points)
        obs = [p for p in self.projections if p.lm in self.points and p.kf in self.alive_kfs]
        assert all(isinstance(p, _JaxProjection) for p in obs) and self.prior is not None
        L = _capacity(len(lms), self.capacity[0])
        M = _capacity(len(obs), self.capacity[1])
        self.capacity = (L, M)
        slot = {kf: i for i, kf in enumerate(self.window)}
        lslot = {lm: i for i, lm in enumerate(lms)}
        n = len(self.window)

        R = np.broadcast_to(np.eye(3), (n_states, 3, 3)).copy()
        p, v, b = np.zeros((n_states, 3)), np.zeros((n_states, 3)), np.zeros((n_states, 6))
        for i, kf in enumerate(self.window):
            T, vi, bg, ba = self.states[kf]
            R[i], p[i], v[i], b[i] = T[:3, :3], T[:3, 3], vi, np.r_[ba, bg]
        # Empty IMU slots repeat a real factor (any finite one: masked out).
        pims = [self.pim[kf] for kf in self.window[1:]] or [self._dummy_pim()]
        pims = pims + [pims[-1]] * (n_states - 1 - len(pims))
        pim = jax.tree.map(lambda *a: np.stack(a), *pims)

        X = np.zeros((L, 3))
        lp = np.zeros((L, 3))
        lpi = np.broadcast_to(np.eye(3), (L, 3, 3)).copy()
        for lm, i in lslot.items():
            X[i] = self.points[lm]
            lp[i], lpi[i] = self.lm_prior[lm]
        ok = np.zeros(L, bool)
        ok[: len(lms)] = True

        ok_k, ok_l = np.zeros(M, np.int32), np.zeros(M, np.int32)
        px, W = np.zeros((M, 2)), np.broadcast_to(np.eye(2), (M, 2, 2)).copy()
        for m, o in enumerate(obs):
            ok_k[m], ok_l[m], px[m], W[m] = slot[o.kf], lslot[o.lm], o.uv, o.W  # type: ignore[attr-defined]
        kk = self.config.robust_threshold_px * np.sqrt(0.5 * (W[:, 0, 0] + W[:, 1, 1]))
        om = np.zeros(M, bool)
        om[: len(obs)] = True

        R0, p0, v0, b0, info = self.prior
        diag = np.zeros((15, 15))
        for a, z in ((0, 6), (6, 9), (9, 15)):
            diag[a:z, a:z] = info[a:z, a:z]
        Tic = self.calib.T_imu_cam
        fields: dict[str, Any] = dict(
            states=WindowStates(*map(jnp.asarray, (R, p, v, b))),
            landmarks=X,
            landmark_mask=ok,
            pims=pim,
            prior_R=R0,
            prior_p=p0,
            prior_pose_information=info[:6, :6],
            prior_v=v0,
            prior_v_information=info[6:9, 6:9],
            prior_b=b0,
            prior_b_information=info[9:, 9:],
            landmark_prior=lp,
            landmark_prior_information=lpi,
            obs_keyframe=ok_k,
            obs_landmark=ok_l,
            obs_px=px,
            obs_information=W,
            obs_kernel_k=kk,
            obs_mask=om,
            R_body_cam=Tic[:3, :3].astype(np.float64),
            t_body_cam=Tic[:3, 3].astype(np.float64),
            K=self.K_vec,
            gravity=self.gravity,
            state_mask=np.arange(n_states) < n,
            imu_mask=np.arange(n_states - 1) < n - 1,
            prior_coupling=info - diag,
            marginal=self.marginal if self.marginal is not None else self._no_marginal(R, p, v, b),
        )
        # float64 on the device (the caller holds jax.enable_x64).
        return jax.tree.map(jnp.asarray, WindowProblem(**fields)), lms

    @staticmethod
    def _no_marginal(R, p, v, b) -> LinearPrior:
        n = 15 * R.shape[0]
        at = WindowStates(*map(jnp.asarray, (R, p, v, b)))
        return LinearPrior(at, jnp.zeros((n, n), at.p.dtype), jnp.zeros(n, at.p.dtype))

    def window_problem(self) -> tuple[WindowProblem, list[int], list[_Projection]]:
        """The current window as the solver sees it at the next solve, with its keyframe ids (state
        slots) and the projection behind each real observation slot, in order."""
        with jax.enable_x64(True):
            problem, _ = self._problem()
        obs = [p for p in self.projections if p.lm in self.points and p.kf in self.alive_kfs]
        return problem, list(self.window), obs

    def _dummy_pim(self) -> Preintegrated:
        with jax.enable_x64(True):
            return jax.tree.map(
                np.asarray,
                _preintegrate(np.zeros((1, 3)), np.zeros((1, 3)), np.full(1, 1e-3), np.zeros(6), self.pnoise),
            )

    def _solve_window(self) -> bool:
        """Solve the window, write the estimate back; False if it came out non-finite."""
        with jax.enable_x64(True):
            problem, lms = self._problem()
            sol = jax.tree.map(np.asarray, _solve(problem, self.solver, None))
        self.solves += 1
        n = len(self.window)
        st = sol.states
        finite = all(np.isfinite(a[:n]).all() for a in st) and np.isfinite(sol.landmarks[: len(lms)]).all()
        if not finite:
            return False
        for i, kf in enumerate(self.window):
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = st.R[i], st.p[i]
            self.states[kf] = (T, st.v[i].copy(), st.b[i, 3:].copy(), st.b[i, :3].copy())
        for i, lm in enumerate(lms):
            self.points[lm] = sol.landmarks[i].copy()
        if n > self.config.window_keyframes:
            self._marginalise(problem, sol, lms)
        return True

    def _marginalise(self, problem: WindowProblem, sol, lms: list[int]) -> None:
        with jax.enable_x64(True):
            mg = jax.tree.map(np.asarray, _marginalise(problem, sol.states, sol.landmarks, self.solver.kernel))
        old = self.window.pop(0)
        del self.pim[self.window[0]]
        self.marginal = mg.marginal
        assert self.prior is not None
        R0, p0, v0, b0, info = self.prior
        self.prior = (R0, p0, v0, b0, np.zeros_like(info))  # folded into the marginal
        self.alive_kfs = set(self.window)
        gone = {lm for i, lm in enumerate(lms) if mg.landmarks_out[i]}
        self.projections = [p for p in self.projections if p.kf != old and p.lm not in gone]
        # Continued landmarks whose track was lost before it saw them again.
        viewed = {p.lm for p in self.projections}
        for lm in [lm for lm in self.points if lm not in viewed and lm not in gone]:
            del self.points[lm]
            self.lm_prior.pop(lm, None)
        # A track whose landmark left goes on as a new landmark, where the old one was, with the
        # weak landmark prior and no views yet: its later views must not meet the views already
        # inside the marginal again, and need not wait to be triangulated afresh either.
        prior = np.eye(3) / self.config.landmark_prior_sigma_m**2
        for tid in [t for t, lm in self.track_landmark.items() if lm in gone]:
            lm = self.next_landmark
            self.next_landmark += 1
            point = self.points[self.track_landmark[tid]].copy()
            self.points[lm], self.lm_prior[lm] = point, (point.copy(), prior)
            self.track_landmark[tid] = lm
            self.counts["continued"] = self.counts.get("continued", 0) + 1
        for lm in gone:
            del self.points[lm]
            self.lm_prior.pop(lm, None)

    def _update(self, graph=None, values=None, stamps=None, remove_outliers: bool = False) -> None:
        raise NotImplementedError("JaxEstimator solves its window in _solve_window")

    def _refresh(self) -> None:
        self.projections = [p for p in self.projections if p.kf in self.alive_kfs and p.lm in self.points]

    # --- keyframes -----------------------------------------------------------------------
    def start(self, kf: int, state: VioState, obs: FrameObservations) -> None:
        self.kf, self.t_s = kf, state.t_s
        self._add_priors(None, None, {}, kf, state)
        self.states[kf] = (state.T_world_imu, state.v_world, state.bias_gyro, state.bias_accel)
        self.window = [kf]
        self.alive_kfs = {kf}
        self._observe(None, {}, [], kf, obs)

    def add(self, kf: int, t_s: float, pim, obs: FrameObservations) -> None:
        """A new keyframe linked to keyframe ``kf - 1`` (``pim``, GTSAM's, is not used: the
        factor is preintegrated here in JAX from the same IMU)."""
        t_prev = self.t_s
        self.kf, self.t_s = kf, float(t_s)
        T_prev, v_prev, bg_prev, ba_prev = self.states[kf - 1]
        b_prev = np.r_[ba_prev, bg_prev].astype(np.float64)
        accel, gyro, dt = integration_pieces(self.imu, t_prev, float(t_s), ba_prev, bg_prev)
        size = _capacity(len(dt), 64)
        pad = size - len(dt)
        with jax.enable_x64(True):
            pim_kf = _preintegrate(
                np.pad(accel, ((0, pad), (0, 0))),
                np.pad(gyro, ((0, pad), (0, 0))),
                np.pad(dt, (0, pad)),
                b_prev,
                self.pnoise,
            )
            Rj, pj, vj = (
                np.asarray(a) for a in predict(pim_kf, T_prev[:3, :3], T_prev[:3, 3], v_prev, b_prev, self.gravity)
            )
            self.pim[kf] = jax.tree.map(np.asarray, pim_kf)
        T_pred = np.eye(4)
        T_pred[:3, :3], T_pred[:3, 3] = Rj, pj
        self.states[kf] = (T_pred, vj, np.asarray(bg_prev, np.float64), np.asarray(ba_prev, np.float64))
        self.window.append(kf)
        self.counts["imu"] += 1
        self._observe(None, {}, [], kf, obs)
        self._initialise_landmarks(None, None, {}, [], kf, T_pred)
        self.alive_kfs.add(kf)
        # The outliers queued at the previous keyframe are already out of self.projections.
        self.counts["outliers"] += len(self.to_remove)
        self.to_remove = []
        if not self._solve_window():
            self.failures.append(VioFailure(kf, float(t_s), "non-finite window solution (ill-posed window)", "restart"))
            self._reset()
            restart = VioState(float(t_s), T_pred, vj, np.asarray(bg_prev), np.asarray(ba_prev))
            self.start(kf, restart, obs)
            return
        self._refresh()
        self._find_outliers()
