"""Trajectory metrics on evo: ATE after SE(3) or 4-DoF alignment, RPE, TUM files.

Trajectories are ``t_s (N,)`` seconds with poses ``T_world_body (N, 4, 4)`` (body-to-world, what
trajectory files store).  An estimate is associated with the reference by timestamp
(``evo.core.sync.associate_trajectories``, nearest time within ``max_time_diff_s``) before any
alignment.

Alignments (applied to the estimate):
- ``"se3"``: Umeyama without scale (``PoseTrajectory3D.align``), 6 DoF.
- ``"4dof"``: yaw about the world z axis (gravity) plus translation, the gauge a VIO leaves
  unobservable.  evo 1.38 has no such alignment (its ``align`` is SE(3)/Sim(3), ``align_origin``
  a single pose), so :func:`align_4dof` solves it in closed form and the transform is applied with
  evo's ``PoseTrajectory3D.transform``.
- ``"none"``: the estimate as it is.

RPE uses ``evo.core.metrics.RPE`` on the translation part over all pairs ``(i, i + delta)`` (as
the TUM benchmark; evo's default steps by ``delta`` and uses ~1/delta as many); evo measures
``delta`` in frames or metres, so a delta in seconds is converted to frames with the median
period of the associated reference.
"""

from __future__ import annotations

import copy
import dataclasses
from pathlib import Path
from typing import Literal

import numpy as np
from evo.core import lie_algebra, metrics, sync
from evo.core.trajectory import PoseTrajectory3D
from evo.core.units import Unit
from evo.tools import file_interface

Alignment = Literal["se3", "4dof", "none"]


def _poses(name: str, t_s, T) -> tuple[np.ndarray, np.ndarray]:
    t_s = np.asarray(t_s, np.float64)
    T = np.asarray(T, np.float64)
    if t_s.ndim != 1 or T.shape != t_s.shape + (4, 4):
        raise ValueError(f"{name}: need t_s (N,) and T (N, 4, 4), got {t_s.shape} and {T.shape}")
    if t_s.size == 0:
        raise ValueError(f"{name}: empty trajectory")
    if np.any(np.diff(t_s) <= 0):
        raise ValueError(f"{name}: timestamps must be strictly increasing (non-monotonic timestamps)")
    if not (np.all(np.isfinite(T)) and np.all(np.isfinite(t_s))):
        raise ValueError(f"{name}: non-finite values")
    return t_s, T


def to_evo_trajectory(t_s: np.ndarray, T_world_body: np.ndarray, name: str = "") -> PoseTrajectory3D:
    """An evo ``PoseTrajectory3D`` from ``t_s (N,)`` and ``T_world_body (N, 4, 4)``."""
    t_s, T = _poses(name or "trajectory", t_s, T_world_body)
    return PoseTrajectory3D(poses_se3=list(T), timestamps=t_s, name=name)


def from_evo_trajectory(traj: PoseTrajectory3D) -> tuple[np.ndarray, np.ndarray]:
    """``(t_s (N,), T_world_body (N, 4, 4))`` of an evo trajectory."""
    return np.asarray(traj.timestamps, np.float64), np.asarray(traj.poses_se3, np.float64)


def write_tum(path: str | Path, t_s: np.ndarray, T_world_body: np.ndarray) -> None:
    """TUM format (``t tx ty tz qx qy qz qw`` per line) through evo's ``file_interface``."""
    file_interface.write_tum_trajectory_file(str(path), to_evo_trajectory(t_s, T_world_body))


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """``(t_s (N,), T_world_body (N, 4, 4))`` from a TUM file (evo's reader)."""
    return from_evo_trajectory(file_interface.read_tum_trajectory_file(str(path)))


def align_4dof(est_xyz: np.ndarray, ref_xyz: np.ndarray) -> np.ndarray:
    """The ``T (4, 4)`` = yaw ``R_z(psi)`` + translation minimising ``sum |R_z p_i + t - q_i|^2``.

    ``est_xyz (N, 3)`` positions ``p``, ``ref_xyz (N, 3)`` positions ``q``.  With centred points
    ``p'``, ``q'`` the cost in ``psi`` is ``const - 2 (A cos psi + B sin psi)`` with
    ``A = sum(p'_x q'_x + p'_y q'_y)``, ``B = sum(p'_x q'_y - p'_y q'_x)``, so
    ``psi = atan2(B, A)`` and ``t = mean(q) - R_z mean(p)`` (z enters the translation only).
    """
    p = np.asarray(est_xyz, np.float64)
    q = np.asarray(ref_xyz, np.float64)
    if p.shape != q.shape or p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 1:
        raise ValueError(f"align_4dof: need two (N, 3) arrays, got {p.shape} and {q.shape}")
    pc, qc = p - p.mean(0), q - q.mean(0)
    A = np.sum(pc[:, 0] * qc[:, 0] + pc[:, 1] * qc[:, 1])
    Bs = np.sum(pc[:, 0] * qc[:, 1] - pc[:, 1] * qc[:, 0])
    psi = np.arctan2(Bs, A)
    c, s = np.cos(psi), np.sin(psi)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return lie_algebra.se3(R, q.mean(0) - R @ p.mean(0))


@dataclasses.dataclass(frozen=True)
class AteResult:
    """Absolute trajectory error (position) after alignment, metres.

    - ``rmse_m``, ``mean_m``, ``median_m``, ``max_m``: statistics of ``|p_est - p_ref|`` over the
      associated poses.
    - ``num_poses``: associated pose pairs.
    - ``alignment (4, 4)``: the transform applied to the estimate (identity for ``"none"``).
    """

    rmse_m: float
    mean_m: float
    median_m: float
    max_m: float
    num_poses: int
    alignment: np.ndarray


@dataclasses.dataclass(frozen=True)
class RpeResult:
    """Relative pose error, translation part, over all pairs ``delta`` apart, metres.

    - ``rmse_m``, ``mean_m``, ``median_m``, ``max_m``; ``num_pairs``.
    - ``delta``, ``delta_unit`` as given; ``delta_frames``: the frame step used when the unit is
      seconds or frames (``None`` for metres).
    """

    rmse_m: float
    mean_m: float
    median_m: float
    max_m: float
    num_pairs: int
    delta: float
    delta_unit: str
    delta_frames: int | None


def associate(t_est, T_est, t_ref, T_ref, max_time_diff_s: float = 0.01) -> tuple[PoseTrajectory3D, PoseTrajectory3D]:
    """``(ref, est)`` evo trajectories reduced to the poses matched by timestamp."""
    ref = to_evo_trajectory(t_ref, T_ref, "reference")
    est = to_evo_trajectory(t_est, T_est, "estimate")
    ref, est = sync.associate_trajectories(ref, est, max_diff=max_time_diff_s)
    return ref, est


def _align(ref: PoseTrajectory3D, est: PoseTrajectory3D, alignment: Alignment) -> tuple[PoseTrajectory3D, np.ndarray]:
    est = copy.deepcopy(est)
    if alignment == "se3":
        if est.num_poses < 3:
            raise ValueError("ate: SE(3) alignment needs at least 3 associated poses")
        r, t, _ = est.align(ref, correct_scale=False)
        return est, lie_algebra.se3(r, t)
    if alignment == "4dof":
        T = align_4dof(est.positions_xyz, ref.positions_xyz)
        est.transform(T)
        return est, T
    if alignment == "none":
        return est, np.eye(4)
    raise ValueError(f"alignment must be 'se3', '4dof' or 'none', got {alignment!r}")


def ate(
    t_est: np.ndarray,
    T_est: np.ndarray,
    t_ref: np.ndarray,
    T_ref: np.ndarray,
    *,
    alignment: Alignment = "se3",
    max_time_diff_s: float = 0.01,
) -> AteResult:
    """ATE of ``T_est (N, 4, 4)`` against ``T_ref (M, 4, 4)`` (module docstring for alignments)."""
    ref, est = associate(t_est, T_est, t_ref, T_ref, max_time_diff_s)
    est, T = _align(ref, est, alignment)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    s = ape.get_all_statistics()
    return AteResult(
        rmse_m=float(s["rmse"]),
        mean_m=float(s["mean"]),
        median_m=float(s["median"]),
        max_m=float(s["max"]),
        num_poses=int(ref.num_poses),
        alignment=T,
    )


def rpe(
    t_est: np.ndarray,
    T_est: np.ndarray,
    t_ref: np.ndarray,
    T_ref: np.ndarray,
    *,
    delta: float = 1.0,
    delta_unit: Literal["s", "frames", "m"] = "s",
    max_time_diff_s: float = 0.01,
) -> RpeResult:
    """Translational RPE over all pairs ``delta`` apart (module docstring)."""
    ref, est = associate(t_est, T_est, t_ref, T_ref, max_time_diff_s)
    frames = None
    if delta_unit == "s":
        period = float(np.median(np.diff(ref.timestamps))) if ref.num_poses > 1 else np.inf
        frames = max(int(round(delta / period)), 1)
        kind, d = Unit.frames, frames
    elif delta_unit == "frames":
        frames = int(delta)
        kind, d = Unit.frames, frames
    elif delta_unit == "m":
        kind, d = Unit.meters, float(delta)
    else:
        raise ValueError(f"rpe: delta_unit must be 's', 'frames' or 'm', got {delta_unit!r}")
    if frames is not None and frames >= ref.num_poses:
        raise ValueError(f"rpe: delta of {frames} frames needs more than {ref.num_poses} associated poses")
    m = metrics.RPE(metrics.PoseRelation.translation_part, delta=d, delta_unit=kind, all_pairs=True)
    m.process_data((ref, est))
    s = m.get_all_statistics()
    return RpeResult(
        rmse_m=float(s["rmse"]),
        mean_m=float(s["mean"]),
        median_m=float(s["median"]),
        max_m=float(s["max"]),
        num_pairs=int(len(m.error)),
        delta=float(delta),
        delta_unit=delta_unit,
        delta_frames=frames,
    )


def trajectory_metrics(
    t_est: np.ndarray,
    T_est: np.ndarray,
    t_ref: np.ndarray,
    T_ref: np.ndarray,
    *,
    rpe_delta_s: float = 1.0,
    max_time_diff_s: float = 0.01,
) -> dict[str, float]:
    """The numbers a VIO table reports, as a flat dict.

    Keys: ``ate_se3_rmse_m``, ``ate_4dof_rmse_m``, ``ate_unaligned_rmse_m`` (ATE RMSE after each
    alignment), ``rpe_trans_rmse_m`` (RPE over ``rpe_delta_s`` seconds), ``num_poses``
    (associated), ``path_length_m`` (of the associated reference).
    """
    alignments: tuple[tuple[str, Alignment], ...] = (("se3", "se3"), ("4dof", "4dof"), ("unaligned", "none"))
    out = {
        f"ate_{name}_rmse_m": ate(t_est, T_est, t_ref, T_ref, alignment=a, max_time_diff_s=max_time_diff_s).rmse_m
        for name, a in alignments
    }
    out["rpe_trans_rmse_m"] = rpe(
        t_est, T_est, t_ref, T_ref, delta=rpe_delta_s, delta_unit="s", max_time_diff_s=max_time_diff_s
    ).rmse_m
    ref, _ = associate(t_est, T_est, t_ref, T_ref, max_time_diff_s)
    out["num_poses"] = float(ref.num_poses)
    out["path_length_m"] = float(ref.path_length)
    return out
