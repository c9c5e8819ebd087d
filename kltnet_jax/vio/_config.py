"""Configuration of the sliding-window VIO back end (:func:`kltnet_jax.vio.run_vio`)."""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

from kltnet_jax.io import UNRECORDED


@dataclasses.dataclass(frozen=True)
class VioConfig:
    """Every tunable of the back end, with the reason for its default.

    Defaults follow VINS-Mono where it has an equivalent (10 keyframes, 10 px keyframe parallax,
    Cauchy kernel at 1.5 px, 3 px outlier rejection).
    """

    # --- Keyframes -------------------------------------------------------------------------
    keyframe_every: int = 4
    """A frame is a keyframe at the latest this many frames after the previous keyframe."""
    keyframe_parallax_px: float = 10.0
    """... or earlier, once the mean pixel displacement of the tracks shared with the previous
    keyframe, after removing the gyro-predicted rotation, reaches this (VINS-Mono's
    MIN_PARALLAX); ``inf`` turns the rule off."""
    keyframe_min_shared_tracks: int = 20
    """... or once fewer tracks than this are shared with the previous keyframe."""
    window_keyframes: int = 10
    """Keyframe states kept in the sliding window; older ones (and landmarks no longer seen by a
    keyframe in the window) are marginalised into a prior."""

    # --- Solver ----------------------------------------------------------------------------
    backend: Literal["gtsam", "jax"] = "gtsam"
    """``"gtsam"``: the window in a GTSAM fixed-lag smoother (``smoother``, ``factorization``);
    ``"jax"``: the same window held as arrays and solved by ``kltnet_jax.vio.jax_backend``
    (float64, differentiable; ``kltnet_jax.vio._jax_estimator`` says what it does differently).
    ``smoother`` and ``factorization`` do not apply to it."""
    smoother: Literal["batch", "incremental"] = "batch"
    """``"batch"``: ``gtsam.BatchFixedLagSmoother`` (Levenberg-Marquardt over the window at every
    keyframe, marginalisation by Schur complement); ``"incremental"``:
    ``gtsam.IncrementalFixedLagSmoother`` (iSAM2).  Batch is the default: see ``_backend``."""
    factorization: Literal["cholesky", "qr"] = "cholesky"
    """How the smoother factorises each linear system.  Cholesky (on the normal equations) is
    several times faster with ~100+ landmarks in the window, but GTSAM's Cholesky declares a
    clique indeterminant when the last diagonal entry of its factor is 2^12 below the one before
    it (``choleskyPartial``, gtsam/base/cholesky.cpp), a test of relative scale, and a window mixes
    very different scales (square-root information ~2e5 for the gyro-bias random walk over 50 ms,
    ~1e-2 along a barely observed landmark depth).  Such a false alarm on a well-posed window is
    rare with many tracks and frequent with very few (synthetic runs with ~7 tracks: 2-4 per 8 s,
    each a restart before this fallback existed); QR, on the whitened Jacobian, has no such
    test.  With ``"cholesky"`` the batch smoother re-solves a failed update with QR once
    (recorded in :attr:`VioResult.failures`); ``"qr"`` always uses QR (~8x slower at 150
    tracks)."""
    optimizer_iterations: int = 3
    """Batch: at most this many Levenberg-Marquardt iterations per keyframe (GTSAM's default
    tolerances may stop it earlier).  Incremental: iSAM2 updates per keyframe (each relinearises
    and re-solves the affected part of the tree once).  Starting from the IMU prediction, 3 reach
    the ATE of 6 on the synthetic benchmark at 1.5x the speed."""
    error_tolerance: float = 1e-5
    """Batch and JAX: Levenberg-Marquardt stops once a step lowers the graph error by less than this,
    absolutely or relative to the error (GTSAM's ``relativeErrorTol`` and ``absoluteErrorTol``,
    whose default this is)."""
    lambda_initial: float = dataclasses.field(default=0.1, metadata={UNRECORDED: 1e-5})
    """Batch: Levenberg-Marquardt's initial damping (GTSAM's default is 1e-5).  Larger damping makes
    each window's linear system better conditioned, so GTSAM's Cholesky declares fewer false
    indeterminant systems and fewer updates need the QR re-solve (each ~25x a normal update).
    Measured 2026-12-17 with the shipped tracker (R6-lk), 3 IMU seeds: 0.1 instead of 1e-5 took
    the re-solves 60 -> 6 / 10 -> 0 / 0 -> 0 on ``vio_fast`` / ``vio_lowtex`` / ``vio`` and, on
    ``kltnet bench vio``'s sequence, the back end 212 -> 53 ms/frame (docs/log/benchmarks.md); every
    row of the VIO ablation (13 rows x 3 sequences x 3 seeds) then moved within its seed spread
    (experiments/results/vio_ablation_2026-12-17/).  The default since then; VIO records written
    before this field existed ran at 1e-5 (the ``UNRECORDED`` metadata), so they count as
    another setting."""

    # --- Visual factors --------------------------------------------------------------------
    robust_kernel: Literal["huber", "cauchy", "none"] = "cauchy"
    """M-estimator on each projection factor's whitened residual."""
    robust_threshold_px: float = 1.5
    """Where the kernel leaves the quadratic regime, as a reprojection error in pixels.  Per
    observation it becomes ``robust_threshold_px * sqrt(tr(W_px) / 2)`` in whitened units, so an
    observation with ``W_px = I / sigma^2`` switches at this many pixels whatever its sigma
    (VINS-Mono: Cauchy(1) on residuals whitened by 1.5 px = 1.5 px)."""
    outlier_threshold_px: float = 3.0
    """After each update, observations whose reprojection error exceeds this many pixels are
    removed from the graph (VINS-Mono's 3 px)."""

    # --- Landmarks -------------------------------------------------------------------------
    landmark_min_observations: int = 3
    """Keyframe observations inside the window a track needs before it is triangulated.  Fewer
    than 2 would leave the point's depth unconstrained (an indeterminant system)."""
    landmark_min_parallax_deg: float = 1.0
    """Minimum angle between the first and the latest viewing ray of a track (world frame, with
    the current pose estimates) before it is triangulated."""
    landmark_min_depth_m: float = 0.1
    """Cheirality: a triangulated point must be at least this far in front of every camera."""
    landmark_max_depth_m: float = 200.0
    """... and not farther than this (a near-infinite point carries no translation information
    and conditions the system badly)."""
    landmark_prior_sigma_m: float = 100.0
    """Standard deviation of a weak prior on each landmark at its triangulated position.  It keeps
    a landmark's 3x3 block positive definite when outlier removal leaves it with a single
    projection factor, or a point drifting behind a camera zeroes a factor's Jacobian (GTSAM's
    cheirality handling), so the system is never singular; at 100 m it is ~4e-8 of the
    information of one 1.5 px observation at 5 m depth (400 px focal length)."""
    low_parallax: Literal["depth_prior", "wait"] = "depth_prior"
    """What a track with ``landmark_min_observations`` keyframe views but less ray parallax than
    ``landmark_min_parallax_deg`` does.  ``"depth_prior"``: it becomes a landmark at
    ``landmark_default_depth_m`` along its first view's ray (or the median depth of the window's
    landmarks in that keyframe, once there are some), with a Gaussian prior of
    ``landmark_depth_prior_ratio`` times that depth along the ray, as VINS-Mono starts every
    feature at a default depth: its views then constrain rotation at any parallax and, through
    the depth prior, translation, so a camera that stands still holds still instead of following
    the IMU alone.  ``"wait"``: it waits for the parallax (no visual factor until then)."""
    low_parallax_max_baseline_m: float = 0.05
    """... only for a track whose first and latest views are less than this far apart (the current
    estimates of their camera centres): a track whose parallax is low because the camera has
    barely moved, where a wrong depth costs little (a reprojection error of ~``f * baseline *
    |1/d - 1/d_true|``).  A track that is low because its point is far waits for the gate, since a
    landmark started at a wrong depth under real motion is marginalised at a wrong linearisation
    point (on a synthetic moving sequence with exact tracks, making every low-parallax track a
    landmark took the ATE from 1.1 to 38 mm).  5 cm is about the baseline at which a point at the
    default depth shows half the parallax gate (5 m * tan 0.5 deg = 4.4 cm)."""
    landmark_default_depth_m: float = 5.0
    """Depth of a low-parallax landmark when the window has no triangulated landmark to take the
    median depth from (VINS-Mono's INIT_DEPTH)."""
    landmark_depth_prior_ratio: float = 1.0
    """Standard deviation of a low-parallax landmark's position prior, as a fraction of its
    initial depth, along the ray and across it (across, the views pin it far more tightly)."""
    min_projection_factors_per_keyframe: float = 5.0
    """A run with fewer projection factors per keyframe than this is flagged as degraded (the
    estimate is then mostly the IMU's): :meth:`VioResult.visual_warnings`."""
    visual_factors: bool = True
    """False: no landmark ever enters the graph (an IMU-only run, for ablations; flagged)."""
    triangulation_iterations: int = 2
    """Damped Gauss-Newton steps after the DLT (``kltnet_jax.geometry.triangulate``)."""
    triangulation_damping: float = 0.1
    """Their fixed damping, in normalised-coordinate units (the paper's lambda)."""

    # --- IMU -------------------------------------------------------------------------------
    gravity: float = 9.81
    """Gravity in m/s^2; the world gravity vector is ``(0, 0, -gravity)``.  Signed: a negative
    value flips it (useful only to test that the sign matters)."""
    imu_integration_sigma: float = 1e-4
    """Continuous-time sigma of the position-integration error GTSAM adds to the preintegrated
    covariance (m/sqrt(s); GTSAM's ``integrationCovariance`` is its square); absorbs what the
    discretisation of the position integral leaves."""

    # --- Prior on the first state (from ground truth: visual-inertial initialisation is out of scope)
    prior_rotation_sigma_rad: float = 1e-3
    prior_position_sigma_m: float = 1e-3
    prior_velocity_sigma_mps: float = 1e-2
    prior_gyro_bias_sigma: float = 1e-2
    """rad/s."""
    prior_accel_bias_sigma: float = 1e-1
    """m/s^2."""
    prior_unknown_velocity_sigma_mps: float = 0.1
    """Used instead of ``prior_velocity_sigma_mps`` when the velocity at the first frame is not
    known but differenced from ground-truth poses (pose-only ground truth)."""
    prior_unknown_gyro_bias_sigma: float = 0.1
    """rad/s; used instead of ``prior_gyro_bias_sigma`` when the biases are not known and start at
    zero (pose-only ground truth; EuRoC's gyro biases reach ~0.08 rad/s)."""
    prior_unknown_accel_bias_sigma: float = 0.5
    """m/s^2; the same for the accelerometer bias."""

    def __post_init__(self):
        positive_ints = ("keyframe_every", "window_keyframes", "optimizer_iterations")
        for name in positive_ints:
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"VioConfig.{name} must be an int >= 1, got {v!r}")
        if not isinstance(self.keyframe_min_shared_tracks, int) or self.keyframe_min_shared_tracks < 0:
            raise ValueError(
                f"VioConfig.keyframe_min_shared_tracks must be an int >= 0, got {self.keyframe_min_shared_tracks!r}"
            )
        if not (
            isinstance(self.lambda_initial, (int, float))
            and self.lambda_initial > 0
            and math.isfinite(self.lambda_initial)
        ):
            raise ValueError(f"VioConfig.lambda_initial must be a finite number > 0, got {self.lambda_initial!r}")
        if self.window_keyframes < 2:
            raise ValueError(f"VioConfig.window_keyframes must be >= 2, got {self.window_keyframes}")
        if not isinstance(self.landmark_min_observations, int) or self.landmark_min_observations < 2:
            raise ValueError(
                f"VioConfig.landmark_min_observations must be an int >= 2 (one view leaves depth "
                f"unconstrained), got {self.landmark_min_observations!r}"
            )
        if self.landmark_min_observations > self.window_keyframes:
            raise ValueError(
                f"VioConfig.landmark_min_observations ({self.landmark_min_observations}) cannot exceed "
                f"window_keyframes ({self.window_keyframes})"
            )
        if self.backend not in ("gtsam", "jax"):
            raise ValueError(f"VioConfig.backend must be 'gtsam' or 'jax', got {self.backend!r}")
        if self.smoother not in ("batch", "incremental"):
            raise ValueError(f"VioConfig.smoother must be 'batch' or 'incremental', got {self.smoother!r}")
        if self.factorization not in ("qr", "cholesky"):
            raise ValueError(f"VioConfig.factorization must be 'cholesky' or 'qr', got {self.factorization!r}")
        if self.robust_kernel not in ("huber", "cauchy", "none"):
            raise ValueError(f"VioConfig.robust_kernel must be 'huber', 'cauchy' or 'none', got {self.robust_kernel!r}")
        positive = (
            "robust_threshold_px",
            "outlier_threshold_px",
            "error_tolerance",
            "landmark_min_depth_m",
            "landmark_max_depth_m",
            "landmark_prior_sigma_m",
            "triangulation_damping",
            "imu_integration_sigma",
            "prior_rotation_sigma_rad",
            "prior_position_sigma_m",
            "prior_velocity_sigma_mps",
            "prior_gyro_bias_sigma",
            "prior_accel_bias_sigma",
            "keyframe_parallax_px",
            "landmark_default_depth_m",
            "landmark_depth_prior_ratio",
            "prior_unknown_velocity_sigma_mps",
            "prior_unknown_gyro_bias_sigma",
            "prior_unknown_accel_bias_sigma",
            "low_parallax_max_baseline_m",
        )
        for name in positive:
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and v > 0) or math.isnan(v):
                raise ValueError(f"VioConfig.{name} must be > 0, got {v!r}")
        if not (self.landmark_min_parallax_deg >= 0):
            raise ValueError(
                f"VioConfig.landmark_min_parallax_deg must be >= 0, got {self.landmark_min_parallax_deg!r}"
            )
        if self.low_parallax not in ("depth_prior", "wait"):
            raise ValueError(f"VioConfig.low_parallax must be 'depth_prior' or 'wait', got {self.low_parallax!r}")
        if not (self.min_projection_factors_per_keyframe >= 0):
            raise ValueError(
                "VioConfig.min_projection_factors_per_keyframe must be >= 0, "
                f"got {self.min_projection_factors_per_keyframe!r}"
            )
        if not math.isfinite(self.gravity):
            raise ValueError(f"VioConfig.gravity must be finite, got {self.gravity!r}")
        if self.landmark_max_depth_m <= self.landmark_min_depth_m:
            raise ValueError("VioConfig.landmark_max_depth_m must exceed landmark_min_depth_m")
