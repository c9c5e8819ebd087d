"""Sliding-window visual-inertial odometry on GTSAM, fed by any tracker's observations.

Per keyframe ``k`` (every :attr:`VioConfig.keyframe_every` frames at the latest, earlier on
parallax or track loss) the graph gains

- states ``X_k`` (``Pose3``, ``T_world_imu``), ``V_k`` (world velocity), ``B_k`` (IMU biases),
  initialised by IMU prediction from keyframe ``k-1``;
- one ``CombinedImuFactor`` between ``k-1`` and ``k`` (``PreintegratedCombinedMeasurements``
  with the midpoint-interpolated samples, bias random walk inside the factor);
- one ``GenericProjectionFactorCal3_S2`` per observation of a landmark, with noise
  ``Robust(kernel, Gaussian.Information(W_px))`` and ``body_P_sensor = T_imu_cam``, so the
  factor's camera is ``T_world_cam = T_world_imu @ T_imu_cam``;
- new landmarks: tracks with at least ``landmark_min_observations`` keyframe observations in the
  window and enough ray parallax, triangulated together by ``kltnet_jax.geometry`` (weighted
  DLT + damped Gauss-Newton) and kept only if in front of every camera and reprojecting within
  ``outlier_threshold_px``; each also gets a weak position prior (:class:`VioConfig`).

The first keyframe is anchored by priors at the given initial state (ground truth in
evaluation: visual-inertial initialisation is out of scope).  Projection factors whose
reprojection error exceeds ``outlier_threshold_px`` after an update leave the graph with the next
update.  The causal per-frame output of a non-keyframe is the IMU prediction from the latest
keyframe estimate; its observations are used only for the keyframe decision.

Smoother.  ``gtsam.BatchFixedLagSmoother`` (the default) re-solves the whole window with
Levenberg-Marquardt at each keyframe and marginalises by an explicit Schur complement after a
successful solve.  That order is what makes it robust here: when GTSAM's Cholesky declares a
well-posed window indeterminant (a scale heuristic, :attr:`VioConfig.factorization`), the new
factors are already in and nothing is marginalised yet, so the same window is re-solved with QR
and the run goes on.  ``gtsam.IncrementalFixedLagSmoother`` (iSAM2, :attr:`VioConfig.smoother`)
is 2-3x faster, but an exception leaves its Bayes tree half-updated, so the only recovery is a
restart, which on synthetic runs with few tracks (3-4 restarts per 12 s) costs 2-6x the ATE;
its maintainers also call it "known to have problems" (borglab/gtsam#1795, #1638).  The
smoother's "time" is the keyframe index, so the lag is exactly ``window_keyframes`` keyframes
whatever their spacing; a landmark's time is the last keyframe that saw it.  Any GTSAM exception
that the QR retry cannot absorb is caught, recorded in :attr:`VioResult.failures` with the
keyframe and GTSAM's message, and the estimator restarts from the IMU prediction at that
keyframe with fresh landmarks.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from typing import Any

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, L, V, X

from ._config import VioConfig
from ._imu import check_imu_covers, integrate, preintegration_params
from ._keyframes import is_keyframe
from ._landmarks import ray_angles_deg, reprojection_errors_px, triangulate_tracks, warm_up_triangulation
from ._result import VioFailure, VioResult, visual_warnings
from ._types import Calibration, FrameObservations, ImuData, ImuNoise, VioState, check_increasing

# A first frame may be this far from the initial state's time (and outside the IMU samples).
_TIME_TOLERANCE_S = 1e-3


@dataclasses.dataclass
class _Projection:
    """One projection factor in the graph (``slot``: its index in the smoother, if known)."""

    kf: int
    lm: int
    uv: np.ndarray
    slot: int | None = None


def _make_smoother(config: VioConfig):
    lag = config.window_keyframes - 0.5  # keeps keyframe indices k - window + 1 .. k
    if config.smoother == "batch":
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(config.optimizer_iterations)
        params.setlambdaInitial(config.lambda_initial)
        params.setRelativeErrorTol(config.error_tolerance)
        params.setAbsoluteErrorTol(config.error_tolerance)
        if config.factorization == "qr":
            params.setLinearSolverType("MULTIFRONTAL_QR")
        return gtsam.BatchFixedLagSmoother(lag, params)
    params = gtsam.ISAM2Params()
    params.setFactorization("QR" if config.factorization == "qr" else "CHOLESKY")
    params.setRelinearizeThreshold(1e-3)
    params.relinearizeSkip = 1
    return gtsam.IncrementalFixedLagSmoother(lag, params)


def _robust_noise(W_px: np.ndarray, config: VioConfig):
    base = gtsam.noiseModel.Gaussian.Information(W_px)
    if config.robust_kernel == "none":
        return base
    k = config.robust_threshold_px * float(np.sqrt(0.5 * (W_px[0, 0] + W_px[1, 1])))
    m = gtsam.noiseModel.mEstimator
    kernel = m.Huber if config.robust_kernel == "huber" else m.Cauchy
    return gtsam.noiseModel.Robust.Create(kernel.Create(k), base)


def _check_types(imu, calib, noise, init_state, config) -> None:
    for name, value, kind in (
        ("imu", imu, ImuData),
        ("calib", calib, Calibration),
        ("noise", noise, ImuNoise),
        ("init_state", init_state, VioState),
        ("config", config, VioConfig),
    ):
        if not isinstance(value, kind):
            raise ValueError(f"run_vio: {name} must be a {kind.__name__}, got {type(value).__name__}")


def _validate(observations, imu, calib, noise, init_state, config) -> np.ndarray:
    _check_types(imu, calib, noise, init_state, config)
    if len(observations) == 0:
        raise ValueError("run_vio: observations is empty")
    for i, o in enumerate(observations):
        if not isinstance(o, FrameObservations):
            raise ValueError(f"run_vio: observations[{i}] must be FrameObservations, got {type(o).__name__}")
    t = np.array([o.t_s for o in observations])
    check_increasing(t, "run_vio: frame timestamps", "frame {i}")
    if abs(init_state.t_s - t[0]) > _TIME_TOLERANCE_S:
        raise ValueError(
            f"run_vio: init_state.t_s = {init_state.t_s:.6f} s must be the first frame's time {t[0]:.6f} s"
        )
    check_imu_covers(imu, t, _TIME_TOLERANCE_S)
    return t


class _Estimator:
    """The sliding window's bookkeeping around one GTSAM fixed-lag smoother."""

    def __init__(self, imu: ImuData, calib: Calibration, noise: ImuNoise, config: VioConfig):
        self.imu, self.calib, self.config = imu, calib, config
        self.params = preintegration_params(noise, config.gravity, config.imu_integration_sigma)
        K = calib.K
        self.cal = gtsam.Cal3_S2(K[0, 0], K[1, 1], K[0, 1], K[0, 2], K[1, 2])
        self.body_P_cam = gtsam.Pose3(calib.T_imu_cam)
        self.K_inv = np.linalg.inv(K)
        self.landmark_prior = gtsam.noiseModel.Isotropic.Sigma(3, config.landmark_prior_sigma_m)
        self.failures: list[VioFailure] = []
        self.counts = dict(landmarks=0, low_parallax=0, rejected=0, projections=0, imu=0, outliers=0)
        # Per keyframe: latest estimate (T_world_imu, v, bias_gyro, bias_accel); kept after it
        # leaves the window, which makes it the smoothed value.
        self.states: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = {}
        self.next_landmark = 0  # landmark keys are never reused, across restarts too
        self._reset()

    # --- window state --------------------------------------------------------------------
    def _reset(self) -> None:
        self.smoother = _make_smoother(self.config)
        self.alive_kfs: set[int] = set()
        self.points: dict[int, np.ndarray] = {}  # alive landmarks -> current estimate
        self.track_landmark: dict[int, int] = {}
        self.pending: dict[int, list[tuple[int, np.ndarray, np.ndarray]]] = {}
        self.projections: list[_Projection] = []
        self.to_remove: list[_Projection] = []  # outliers found, removed by the next update

    def _T_cam_world(self, kf: int, T_world_imu: np.ndarray | None = None) -> np.ndarray:
        T = self.states[kf][0] if T_world_imu is None else T_world_imu
        return np.linalg.inv(T @ self.calib.T_imu_cam)

    # --- building blocks -----------------------------------------------------------------
    def _add_priors(self, graph, values, stamps, kf: int, state: VioState) -> None:
        c = self.config
        pose = gtsam.Pose3(state.T_world_imu)
        bias = gtsam.imuBias.ConstantBias(state.bias_accel, state.bias_gyro)
        pose_sigmas = np.r_[np.full(3, c.prior_rotation_sigma_rad), np.full(3, c.prior_position_sigma_m)]
        bias_sigmas = np.r_[np.full(3, c.prior_accel_bias_sigma), np.full(3, c.prior_gyro_bias_sigma)]
        graph.add(gtsam.PriorFactorPose3(X(kf), pose, gtsam.noiseModel.Diagonal.Sigmas(pose_sigmas)))
        vel_noise = gtsam.noiseModel.Isotropic.Sigma(3, c.prior_velocity_sigma_mps)
        graph.add(gtsam.PriorFactorVector(V(kf), state.v_world, vel_noise))
        graph.add(gtsam.PriorFactorConstantBias(B(kf), bias, gtsam.noiseModel.Diagonal.Sigmas(bias_sigmas)))
        values.insert(X(kf), pose)
        values.insert(V(kf), state.v_world)
        values.insert(B(kf), bias)
        for key in (X(kf), V(kf), B(kf)):
            stamps[key] = float(kf)

    def _add_projection(self, graph, new: list, kf: int, lm: int, uv: np.ndarray, W_px: np.ndarray) -> None:
        graph.add(
            gtsam.GenericProjectionFactorCal3_S2(
                uv, _robust_noise(W_px, self.config), X(kf), L(lm), self.cal, self.body_P_cam
            )
        )
        rec = _Projection(kf, lm, uv)
        new.append((graph.size() - 1, rec))
        self.projections.append(rec)
        self.counts["projections"] += 1

    def _observe(self, graph, stamps, new: list, kf: int, obs: FrameObservations) -> None:
        """Factors for landmarks already in the window; everything else waits in ``pending``."""
        oldest = kf - self.config.window_keyframes + 1
        for tid, uv, W in zip(obs.track_ids.tolist(), obs.uv, obs.W):
            lm = self.track_landmark.get(tid)
            if lm is not None and lm in self.points:
                self._add_projection(graph, new, kf, lm, uv, W)
                stamps[L(lm)] = float(kf)
            else:
                self.track_landmark.pop(tid, None)
                self.pending.setdefault(tid, []).append((kf, uv, W))
        # A track absent from this keyframe is lost (trackers do not revive ids); views older
        # than the window cannot get factors any more.
        seen = set(obs.track_ids.tolist())
        for tid in list(self.pending):
            views = [v for v in self.pending[tid] if v[0] >= oldest]
            if tid not in seen or not views:
                del self.pending[tid]
            else:
                self.pending[tid] = views

    def _initialise_landmarks(self, graph, values, stamps, new: list, kf: int, T_world_imu_kf: np.ndarray) -> None:
        c = self.config
        if not c.visual_factors:
            return
        ready = [tid for tid, v in self.pending.items() if len(v) >= c.landmark_min_observations]
        if not ready:
            return
        poses = {j: self._T_cam_world(j) for j in self.alive_kfs if j != kf}
        poses[kf] = self._T_cam_world(kf, T_world_imu_kf)
        first = np.array([self.pending[t][0][1] for t in ready])
        last = np.array([self.pending[t][-1][1] for t in ready])
        R_first = np.array([poses[self.pending[t][0][0]][:3, :3].T for t in ready])
        R_last = np.array([poses[self.pending[t][-1][0]][:3, :3].T for t in ready])
        angle = ray_angles_deg(first, last, R_first, R_last, self.K_inv)
        low = [t for t, a in zip(ready, angle) if not a >= c.landmark_min_parallax_deg]
        ready = [t for t, a in zip(ready, angle) if a >= c.landmark_min_parallax_deg]
        if ready:
            self._triangulate_landmarks(graph, values, stamps, new, kf, ready, poses)
        if low and c.low_parallax == "depth_prior":
            self._low_parallax_landmarks(graph, values, stamps, new, kf, low, poses)

    def _new_landmark(self, graph, values, stamps, new: list, kf: int, tid: int, point: np.ndarray, prior) -> None:
        lm = self.next_landmark
        self.next_landmark += 1
        values.insert(L(lm), point)
        graph.add(gtsam.PriorFactorPoint3(L(lm), point, prior))
        for j, u, W in self.pending[tid]:
            self._add_projection(graph, new, j, lm, u, W)
        stamps[L(lm)] = float(kf)
        self.points[lm] = point
        self.track_landmark[tid] = lm
        del self.pending[tid]
        self.counts["landmarks"] += 1

    def _low_parallax_landmarks(self, graph, values, stamps, new: list, kf: int, tids: list[int], poses: dict) -> None:
        """Tracks below the parallax gate: a landmark at a default depth along the first view's
        ray with a prior as wide as that depth (:attr:`VioConfig.low_parallax`).  One whose views
        disagree with that point by more than ``outlier_threshold_px`` waits: it has parallax
        enough to be triangulated soon, or is an outlier."""
        c = self.config
        depth: dict[int, float] = {}
        centre = {j: -T[:3, :3].T @ T[:3, 3] for j, T in poses.items()}
        for tid in tids:
            views = self.pending[tid]
            j0, uv0, _ = views[0]
            if not np.linalg.norm(centre[views[-1][0]] - centre[j0]) < c.low_parallax_max_baseline_m:
                continue
            if j0 not in depth:
                depth[j0] = self._median_depth(poses[j0])
            d = depth[j0]
            T_world_cam = np.linalg.inv(poses[j0])
            point = T_world_cam[:3, :3] @ (d * (self.K_inv @ np.r_[uv0, 1.0])) + T_world_cam[:3, 3]
            uv = np.array([v[1] for v in views])
            T = np.array([poses[v[0]] for v in views])
            err, _ = reprojection_errors_px(np.broadcast_to(point, (len(views), 3)), T, uv, self.calib.K)
            if not np.all(err <= c.outlier_threshold_px):
                self.counts["rejected"] += 1
                continue
            prior = gtsam.noiseModel.Isotropic.Sigma(3, c.landmark_depth_prior_ratio * d)
            self._new_landmark(graph, values, stamps, new, kf, tid, point, prior)
            self.counts["low_parallax"] += 1

    def _median_depth(self, T_cam_world: np.ndarray) -> float:
        """Median depth of the window's landmarks in front of a camera, or the default depth."""
        if self.points:
            P = np.array(list(self.points.values()))
            z = P @ T_cam_world[2, :3] + T_cam_world[2, 3]
            z = z[(z >= self.config.landmark_min_depth_m) & (z <= self.config.landmark_max_depth_m)]
            if len(z):
                return float(np.median(z))
        return self.config.landmark_default_depth_m

    def _triangulate_landmarks(self, graph, values, stamps, new: list, kf: int, ready: list[int], poses: dict) -> None:
        c = self.config
        n_views = c.window_keyframes
        Bn = len(ready)
        uv = np.zeros((Bn, n_views, 2))
        Wp = np.broadcast_to(np.eye(2), (Bn, n_views, 2, 2)).copy()
        T = np.broadcast_to(np.eye(4), (Bn, n_views, 4, 4)).copy()
        mask = np.zeros((Bn, n_views), bool)
        for b, tid in enumerate(ready):
            for n, (j, u, W) in enumerate(self.pending[tid]):
                uv[b, n], Wp[b, n], T[b, n], mask[b, n] = u, W, poses[j], True
        tri = triangulate_tracks(
            uv,
            Wp,
            T,
            mask,
            self.calib.K,
            iterations=c.triangulation_iterations,
            damping=c.triangulation_damping,
            min_depth=c.landmark_min_depth_m,
            max_depth=c.landmark_max_depth_m,
        )
        for b, tid in enumerate(ready):
            views = self.pending[tid]
            err = tri.reprojection_px[b, : len(views)]
            if not tri.ok[b] or np.any(err > c.outlier_threshold_px):
                self.counts["rejected"] += 1
                if tri.ok[b]:
                    # Drop the views that disagree; the track retries at the next keyframe.
                    self.pending[tid] = [v for v, e in zip(views, err) if e <= c.outlier_threshold_px]
                continue
            self._new_landmark(graph, values, stamps, new, kf, tid, tri.points[b], self.landmark_prior)

    def _update(self, graph=None, values=None, stamps=None, remove_outliers: bool = False) -> None:
        graph = gtsam.NonlinearFactorGraph() if graph is None else graph
        values = gtsam.Values() if values is None else values
        slots = self._outlier_slots() if remove_outliers else []
        try:
            self.smoother.update(graph, values, stamps or {}, slots)
        except RuntimeError as e:
            if self.config.smoother != "batch" or self.config.factorization != "cholesky":
                raise
            # The batch smoother has taken in the new factors and values before it solves, and
            # marginalises only after a successful solve: an empty update re-solves the same
            # window.  Its parameters are held by reference, so QR applies to this one solve.
            self.failures.append(VioFailure(self.kf, self.t_s, f"{type(e).__name__}: {e}", "qr"))
            params = self.smoother.params()
            params.setLinearSolverType("MULTIFRONTAL_QR")
            try:
                self.smoother.update()
            finally:
                params.setLinearSolverType("MULTIFRONTAL_CHOLESKY")
        if remove_outliers:
            self.counts["outliers"] += len(slots)
            self.to_remove = []

    def _new_slots(self, new: list) -> None:
        if self.config.smoother == "incremental":
            idx = list(self.smoother.getISAM2Result().getNewFactorsIndices())
            for pos, rec in new:
                rec.slot = int(idx[pos])

    def _refresh(self) -> None:
        """Pull the estimate; forget keyframes, landmarks and factors that were marginalised."""
        est = self.smoother.calculateEstimate()
        alive = set(self.smoother.timestamps().keys())
        self.alive_kfs = {j for j in self.alive_kfs if X(j) in alive}
        for j in self.alive_kfs:
            bias = est.atConstantBias(B(j))
            self.states[j] = (est.atPose3(X(j)).matrix(), est.atVector(V(j)), bias.gyroscope(), bias.accelerometer())
        self.points = {lm: est.atPoint3(L(lm)) for lm in self.points if L(lm) in alive}
        self.projections = [p for p in self.projections if p.kf in self.alive_kfs and p.lm in self.points]

    def _find_outliers(self) -> None:
        """Queue the projection factors that reproject beyond ``outlier_threshold_px``.

        They leave the graph with the next update (``factorsToRemove``) rather than in an extra
        update now: a second solve per keyframe would double the cost, and until then the robust
        kernel already bounds their pull.
        """
        if not self.projections:
            return
        Tcw = {j: self._T_cam_world(j) for j in self.alive_kfs}
        P = np.array([self.points[p.lm] for p in self.projections])
        T = np.array([Tcw[p.kf] for p in self.projections])
        uv = np.array([p.uv for p in self.projections])
        err, _ = reprojection_errors_px(P, T, uv, self.calib.K)
        bad = ~(err <= self.config.outlier_threshold_px)  # NaN / behind the camera count as bad
        if not bad.any():
            return
        out = [p for p, b in zip(self.projections, bad) if b]
        self.to_remove.extend(out)
        self.projections = [p for p, b in zip(self.projections, bad) if not b]
        # A landmark that lost views and has fewer than two left is no longer tied to its track
        # (the weak prior keeps it determinate until it is marginalised); the track may start a
        # fresh landmark.  Landmarks with one view left because the others were marginalised
        # are untouched: the marginal factor constrains them.
        per_lm: dict[int, int] = {}
        for p in self.projections:
            per_lm[p.lm] = per_lm.get(p.lm, 0) + 1
        hit = {p.lm for p in out if per_lm.get(p.lm, 0) < 2}
        if hit:
            for tid in [t for t, lm in self.track_landmark.items() if lm in hit]:
                del self.track_landmark[tid]
            for lm in hit:
                self.points.pop(lm, None)
            self.projections = [p for p in self.projections if p.lm not in hit]

    def _outlier_slots(self) -> list[int]:
        """Smoother slots of the queued outliers (resolved just before the update that removes them)."""
        if not self.to_remove:
            return []
        if self.config.smoother == "batch":
            # The batch smoother does not report where it put a factor; find them by keys.
            where = {(p.kf, p.lm): p for p in self.to_remove}
            factors = self.smoother.getFactors()
            for i in range(factors.size()):
                f = factors.at(i)
                if f is None or f.size() != 2 or not isinstance(f, gtsam.GenericProjectionFactorCal3_S2):
                    continue
                s0, s1 = (gtsam.Symbol(k) for k in f.keys())
                rec = where.get((s0.index(), s1.index()))
                if rec is not None and chr(s0.chr()) == "x" and chr(s1.chr()) == "l":
                    rec.slot = i
        return sorted({p.slot for p in self.to_remove if p.slot is not None})

    # --- keyframes -----------------------------------------------------------------------
    def start(self, kf: int, state: VioState, obs: FrameObservations) -> None:
        """First keyframe of a window: priors at ``state``, observations wait for more views."""
        self.kf, self.t_s = kf, state.t_s
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        stamps: dict[int, float] = {}
        self._add_priors(graph, values, stamps, kf, state)
        self.states[kf] = (state.T_world_imu, state.v_world, state.bias_gyro, state.bias_accel)
        self.alive_kfs = {kf}
        self._observe(graph, stamps, [], kf, obs)
        self._update(graph, values, stamps)
        self._refresh()

    def add(self, kf: int, t_s: float, pim: gtsam.PreintegratedCombinedMeasurements, obs: FrameObservations) -> None:
        """A new keyframe linked to keyframe ``kf - 1`` by ``pim``."""
        self.kf, self.t_s = kf, float(t_s)
        T_prev, v_prev, bg_prev, ba_prev = self.states[kf - 1]
        bias_prev = gtsam.imuBias.ConstantBias(ba_prev, bg_prev)
        pred = pim.predict(gtsam.NavState(gtsam.Pose3(T_prev), v_prev), bias_prev)
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        stamps: dict[int, float] = {}
        new: list[tuple[int, _Projection]] = []
        values.insert(X(kf), pred.pose())
        values.insert(V(kf), pred.velocity())
        values.insert(B(kf), bias_prev)
        for key in (X(kf), V(kf), B(kf)):
            stamps[key] = float(kf)
        graph.add(gtsam.CombinedImuFactor(X(kf - 1), V(kf - 1), X(kf), V(kf), B(kf - 1), B(kf), pim))
        self.counts["imu"] += 1
        self._observe(graph, stamps, new, kf, obs)
        self._initialise_landmarks(graph, values, stamps, new, kf, pred.pose().matrix())
        try:
            self._update(graph, values, stamps, remove_outliers=True)
            self._new_slots(new)
            for _ in range(self.config.optimizer_iterations - 1 if self.config.smoother == "incremental" else 0):
                self._update()
            self.alive_kfs.add(kf)
            self._refresh()
        except (RuntimeError, IndexError) as e:
            # GTSAM's C++ exceptions (IndeterminantLinearSystemException, out-of-range keys in a
            # marginalisation) arrive as RuntimeError / IndexError.  Only GTSAM calls are inside
            # this block, so a bug of ours is not mistaken for one.
            self.failures.append(VioFailure(kf, float(t_s), f"{type(e).__name__}: {e}", "restart"))
            self._reset()
            restart = VioState(t_s, pred.pose().matrix(), pred.velocity(), bg_prev, ba_prev)
            self.start(kf, restart, obs)
            return
        self._find_outliers()


def run_vio(
    observations: Sequence[FrameObservations],
    imu: ImuData,
    calib: Calibration,
    noise: ImuNoise,
    init_state: VioState,
    config: VioConfig = VioConfig(),
) -> VioResult:
    """Run the sliding-window VIO over a sequence (module docstring for the model).

    - ``observations``: one :class:`FrameObservations` per camera frame, strictly increasing
      times (see :func:`observations_from_tracks`).
    - ``imu``: samples covering the frames, at least one in every frame interval.
    - ``calib``: ``K`` of the observations' (undistorted) pixels and ``T_imu_cam``.
    - ``noise``: continuous-time IMU noise densities and random walks.
    - ``init_state``: the state at the first frame's time (priors on keyframe 0).

    Raises ValueError, naming the problem, for non-monotonic frame times, an IMU that leaves a
    frame interval empty or does not span the frames, an initial state at another time, and (from
    the input types) non-SPD ``W`` or non-monotonic IMU times.  The whole sequence is checked
    before any work; :class:`VioStream` is the same estimator fed one frame at a time.
    """
    _validate(observations, imu, calib, noise, init_state, config)
    stream = VioStream(imu, calib, noise, init_state, config)
    for o in observations:
        stream.push(o)
    return stream.result()


@dataclasses.dataclass(frozen=True)
class WindowView:
    """:meth:`VioStream.window`: the window's arrays and what each slot is.

    - ``problem``: the JAX back end's ``WindowProblem`` (float64, masked slots);
    - ``state_frame (K,)``: the frame index of each state slot (-1: empty);
    - ``obs_frame (M,)``, ``obs_track (M,)``: frame and track id of each observation slot (-1: empty
      slot; a track id of -1 in a real slot: its landmark was cut loose as an outlier)."""

    problem: Any
    state_frame: np.ndarray
    obs_frame: np.ndarray
    obs_track: np.ndarray


class VioStream:
    """:func:`run_vio` one frame at a time, for a front end that produces frames while the back
    end runs (a live camera, or a tracker in another thread): ``push`` each frame's
    observations as they come, ``result`` at the end.  The same frames in the same order give
    exactly :func:`run_vio`'s result.

    Each frame is checked when pushed (a FrameObservations, later than the previous frame, IMU
    samples in the interval since it and up to it; the first frame at ``init_state``'s time);
    a bad frame raises ValueError and leaves the stream as it was.
    """

    def __init__(
        self, imu: ImuData, calib: Calibration, noise: ImuNoise, init_state: VioState, config: VioConfig = VioConfig()
    ):
        _check_types(imu, calib, noise, init_state, config)
        self._imu, self._calib, self._config, self._init = imu, calib, config, init_state
        if config.backend == "jax":
            from ._jax_estimator import JaxEstimator  # JAX's window solver, compiled on first use

            self._est: _Estimator = JaxEstimator(imu, calib, noise, config)
        else:
            self._est = _Estimator(imu, calib, noise, config)
        self._frame_t: list[float] = []
        self._frame_T: list[np.ndarray] = []
        self._frame_kf: list[bool] = []
        self._frame_time: list[float] = []
        self._kf_frames: list[int] = []
        self._online: list[np.ndarray] = []
        self._active: list[int] = []
        self._last_obs: dict[int, FrameObservations] = {}
        self._pim: gtsam.PreintegratedCombinedMeasurements | None = None

    def warm_up(self) -> None:
        """Trace and compile the landmark triangulation (JAX) for every batch shape a sequence
        can use, so that the first keyframes do not pay ~2 s for it; what a live system does before
        its camera starts.  Optional: without it the first keyframe that triangulates does it."""
        c = self._config
        warm_up_triangulation(
            c.window_keyframes, self._calib.K, iterations=c.triangulation_iterations, damping=c.triangulation_damping
        )

    def window(self) -> WindowView:
        """The JAX back end's window as it stands (``VioConfig(backend="jax")``): the
        :class:`~kltnet_jax.vio.jax_backend.WindowProblem` its last solve started from, with the
        frame, track and pixel behind each slot, to differentiate or inspect it
        (``solve_window(view.problem, ..., adjoint=...)``)."""
        from ._jax_estimator import JaxEstimator

        if not isinstance(self._est, JaxEstimator):
            raise ValueError(
                "VioStream.window: only the JAX back end holds its window as arrays (VioConfig(backend='jax'))"
            )
        problem, kfs, obs = self._est.window_problem()
        lm_track = {lm: t for t, lm in self._est.track_landmark.items()}
        M = problem.obs_mask.shape[0]
        state_frame = np.full(problem.states.p.shape[0], -1, np.int64)
        state_frame[: len(kfs)] = [self._kf_frames[k] for k in kfs]
        obs_frame, obs_track = np.full(M, -1, np.int64), np.full(M, -1, np.int64)
        obs_frame[: len(obs)] = [self._kf_frames[o.kf] for o in obs]
        obs_track[: len(obs)] = [lm_track.get(o.lm, -1) for o in obs]
        return WindowView(problem, state_frame, obs_frame, obs_track)

    @property
    def frames(self) -> int:
        """Frames pushed so far."""
        return len(self._frame_t)

    def _new_pim(self, kf: int) -> gtsam.PreintegratedCombinedMeasurements:
        _, _, bg, ba = self._est.states[kf]
        return gtsam.PreintegratedCombinedMeasurements(self._est.params, gtsam.imuBias.ConstantBias(ba, bg))

    def _check(self, o: FrameObservations) -> None:
        f = len(self._frame_t)
        if not isinstance(o, FrameObservations):
            raise ValueError(f"VioStream.push: frame {f} must be FrameObservations, got {type(o).__name__}")
        if f == 0:
            if abs(self._init.t_s - o.t_s) > _TIME_TOLERANCE_S:
                raise ValueError(
                    f"run_vio: init_state.t_s = {self._init.t_s:.6f} s must be the first frame's time {o.t_s:.6f} s"
                )
            check_imu_covers(self._imu, np.array([o.t_s]), _TIME_TOLERANCE_S)
            return
        t_prev = self._frame_t[-1]
        if not o.t_s > t_prev:
            raise ValueError(
                f"VioStream.push: frame timestamps must be strictly increasing (non-monotonic timestamps): "
                f"frame {f} at {o.t_s:.9f} s follows frame {f - 1} at {t_prev:.9f} s"
            )
        try:
            check_imu_covers(self._imu, np.array([t_prev, o.t_s]), _TIME_TOLERANCE_S)
        except ValueError as e:
            raise ValueError(f"VioStream.push: frame {f}: {e}") from None

    def push(self, o: FrameObservations) -> None:
        """Add the next frame's observations (and run the update if it becomes a keyframe)."""
        self._check(o)
        est, calib, config = self._est, self._calib, self._config
        f = len(self._frame_t)
        t0 = time.perf_counter()
        if f == 0:
            est.start(0, self._init, o)
            # Recorded once the estimator has taken the frame: a frame it refused is not counted.
            self._frame_t.append(o.t_s)
            self._kf_frames.append(0)
            self._online.append(est.states[0][0])
            self._active.append(len(est.points))
            self._frame_T.append(np.array(est.states[0][0]))  # a copy, as run_vio's array held
            self._frame_kf.append(True)
            self._last_obs[0] = o
            self._pim = self._new_pim(0)
            self._frame_time.append(time.perf_counter() - t0)
            return
        pim = self._pim
        assert pim is not None  # set when frame 0 was pushed
        integrate(pim, self._imu, self._frame_t[-1], o.t_s)
        kf = len(self._kf_frames) - 1
        # Camera rotation since the last keyframe, from the gyro alone.
        R_ic = calib.T_imu_cam[:3, :3]
        R_cam_kfcam = R_ic.T @ pim.deltaRij().matrix().T @ R_ic
        if is_keyframe(f, self._kf_frames[-1], o, self._last_obs[self._kf_frames[-1]], R_cam_kfcam, calib.K, config):
            est.add(kf + 1, o.t_s, pim, o)
            self._kf_frames.append(f)
            self._last_obs = {f: o}
            self._online.append(est.states[kf + 1][0])
            self._active.append(len(est.points))
            self._frame_T.append(np.array(est.states[kf + 1][0]))
            self._frame_kf.append(True)
            self._pim = self._new_pim(kf + 1)
        else:
            T_prev, v_prev, bg, ba = est.states[kf]
            pred = pim.predict(gtsam.NavState(gtsam.Pose3(T_prev), v_prev), gtsam.imuBias.ConstantBias(ba, bg))
            self._frame_T.append(pred.pose().matrix())
            self._frame_kf.append(False)
        self._frame_t.append(o.t_s)
        self._frame_time.append(time.perf_counter() - t0)

    def result(self) -> VioResult:
        """The estimate over the frames pushed so far (smoothed keyframes, causal frames)."""
        if not self._frame_t:
            raise ValueError("VioStream.result: no frame pushed yet")
        est, kf_frames = self._est, self._kf_frames
        states = [est.states[k] for k in range(len(kf_frames))]
        c = est.counts
        frame_t = np.array(self._frame_t)
        return VioResult(
            t_s=frame_t[kf_frames],
            frame_index=np.array(kf_frames, np.int64),
            T_world_imu=np.array([s[0] for s in states]),
            v_world=np.array([s[1] for s in states]),
            bias_gyro=np.array([s[2] for s in states]),
            bias_accel=np.array([s[3] for s in states]),
            T_world_imu_online=np.array(self._online),
            active_landmarks=np.array(self._active, np.int64),
            frame_t_s=frame_t,
            frame_is_keyframe=np.array(self._frame_kf, bool),
            frame_T_world_imu=np.array(self._frame_T),
            frame_time_s=np.array(self._frame_time),
            num_landmarks=c["landmarks"],
            num_landmarks_rejected=c["rejected"],
            num_projection_factors=c["projections"],
            num_imu_factors=c["imu"],
            num_outliers=c["outliers"],
            failures=tuple(est.failures),
            num_low_parallax_landmarks=c["low_parallax"],
            warnings=visual_warnings(c["projections"], len(kf_frames), self._config),
        )
