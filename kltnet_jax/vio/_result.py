"""What :func:`kltnet_jax.vio.run_vio` returns."""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class VioFailure:
    """A GTSAM exception the back end caught.

    - ``keyframe``, ``t_s``: where it happened; ``message``: the exception's type and text (GTSAM
      names the variable it was eliminating, e.g. ``x64``).
    - ``recovery``: ``"qr"`` (the batch smoother re-solved the same window with QR and went on) or
      ``"restart"`` (the window was dropped and the estimator restarted from the IMU prediction at
      this keyframe, with fresh landmarks).
    """

    keyframe: int
    t_s: float
    message: str
    recovery: str


@dataclasses.dataclass(frozen=True)
class VioResult:
    """What :func:`kltnet_jax.vio.run_vio` estimated; ``K`` keyframes, ``F`` frames.

    Keyframes:
    - ``t_s (K,)``, ``frame_index (K,)``: time and index into the input frames.
    - ``T_world_imu (K, 4, 4)``, ``v_world (K, 3)``, ``bias_gyro (K, 3)``, ``bias_accel (K, 3)``:
      the fixed-lag smoothed state, i.e. the last estimate before the keyframe left the window.
    - ``T_world_imu_online (K, 4, 4)``: the estimate right after the keyframe's own update
      (what a real-time system outputs at that instant).
    - ``active_landmarks (K,)``: landmarks in the window after that keyframe's update.

    Frames:
    - ``frame_t_s (F,)``, ``frame_is_keyframe (F,)``.
    - ``frame_T_world_imu (F, 4, 4)``: causal estimate: a keyframe's online estimate, or for
      another frame the IMU prediction from the latest keyframe's estimate.
    - ``frame_time_s (F,)``: wall-clock seconds spent on each frame.

    Totals: ``num_landmarks`` (initialised), ``num_landmarks_rejected`` (triangulation attempts
    failing the solver / depth / reprojection checks; a track retries at later keyframes, so one
    track can count several times), ``num_projection_factors`` (added),
    ``num_imu_factors``, ``num_outliers`` (projection factors removed after an update);
    ``failures``: caught GTSAM exceptions.
    """

    t_s: np.ndarray
    frame_index: np.ndarray
    T_world_imu: np.ndarray
    v_world: np.ndarray
    bias_gyro: np.ndarray
    bias_accel: np.ndarray
    T_world_imu_online: np.ndarray
    active_landmarks: np.ndarray
    frame_t_s: np.ndarray
    frame_is_keyframe: np.ndarray
    frame_T_world_imu: np.ndarray
    frame_time_s: np.ndarray
    num_landmarks: int
    num_landmarks_rejected: int
    num_projection_factors: int
    num_imu_factors: int
    num_outliers: int
    failures: tuple[VioFailure, ...]
    num_low_parallax_landmarks: int = 0
    """Of ``num_landmarks``, those started below the parallax gate at a default depth
    (:attr:`VioConfig.low_parallax`)."""
    warnings: tuple[str, ...] = ()
    """Why the estimate is degraded, if it is: no or few visual factors (:func:`visual_warnings`)."""


def visual_warnings(projection_factors: int, keyframes: int, config) -> tuple[str, ...]:
    """The warnings of a run with ``projection_factors`` over ``keyframes``: none while it has at
    least ``config.min_projection_factors_per_keyframe`` per keyframe; else what the estimate is."""
    if not config.visual_factors:
        return ("visual factors are switched off (VioConfig.visual_factors=False): the estimate is the IMU alone",)
    if projection_factors == 0:
        return (
            f"no visual factors over {keyframes} keyframes (no track reached a landmark): "
            "the estimate is the IMU alone",
        )
    per = projection_factors / max(keyframes, 1)
    if per < config.min_projection_factors_per_keyframe:
        return (
            f"few visual factors: {per:.1f} projection factors per keyframe over {keyframes} keyframes "
            f"(fewer than {config.min_projection_factors_per_keyframe:g}): the estimate is mostly the IMU's",
        )
    return ()
