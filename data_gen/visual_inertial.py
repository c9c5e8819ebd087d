"""Synthetic visual-inertial sequences: rendered frames plus the IMU and GT states of the same motion."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
from jaxtyping import Float, Int

from kltnet_jax.geometry import make_pose

from .config import DatasetConfig, ImuConfig, SequenceConfig, config_from_dict
from .imu import ImuData, simulate_imu
from .sequence import Sequence, generate_motion, generate_sequence_and_motion
from .storage import DatasetError
from .trajectory import RigTrajectory

_IMU_STREAM = 0x1A0  # spawn-key tag of the IMU noise stream (any constant distinct from other streams)


@dataclasses.dataclass(frozen=True)
class VISequence:
    """A rendered sequence with its IMU; every timestamp is absolute int64 nanoseconds."""

    sequence: Sequence
    """Frames, depth, K and ``T_world_cam`` at ``cam_t_ns``."""
    cam_t_ns: Int[np.ndarray, " T"]
    """Frame timestamps."""
    imu: ImuData
    """IMU samples (measurements and true biases) at ``imu.t_ns``."""
    T_world_imu: Float[np.ndarray, "N 4 4"]
    """GT pose of the IMU (body) at ``imu.t_ns``."""
    v_world: Float[np.ndarray, "N 3"]
    """GT velocity of the IMU origin in the world at ``imu.t_ns`` (m/s)."""
    T_imu_cam: Float[np.ndarray, "4 4"]
    """Camera-to-IMU extrinsic."""
    imu_config: ImuConfig
    """Rates, noise densities and extrinsic the sequence was made with."""
    trajectory: RigTrajectory
    """The continuous motion (spline time = seconds since ``cam_t_ns[0]``)."""


def imu_noise_seed(seed: "int | np.random.SeedSequence", noise_seed: int) -> np.random.SeedSequence:
    """The IMU noise stream of scene ``seed``: independent of the scene draws and of other noise seeds."""
    ss = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
    return np.random.SeedSequence(ss.entropy, spawn_key=(*ss.spawn_key, _IMU_STREAM, int(noise_seed)))


def _imu_along(
    traj: RigTrajectory,
    imu_cfg: ImuConfig,
    seed: "int | np.random.SeedSequence",
    noise_seed: int | None,
) -> ImuData:
    rng = np.random.default_rng(imu_noise_seed(seed, imu_cfg.noise_seed if noise_seed is None else noise_seed))
    imu = simulate_imu(traj.spline, traj.imu_times_ns(), imu_cfg, rng)
    return dataclasses.replace(imu, t_ns=imu.t_ns + int(imu_cfg.start_time_ns))


def resimulate_imu(sequence_dir: "str | Path", noise_seed: int) -> ImuData:
    """The IMU of a generated visual-inertial sequence under another noise seed, without rendering.

    ``sequence_dir`` is a sequence folder of ``python -m data_gen --format euroc`` (its dataset's
    ``manifest.json`` one level up holds the config, its ``sequence.json`` the seed).  The motion,
    and so the noise-free IMU, the frames and the ground truth, are those on disk; only the noise
    and bias draws change (``noise_seed`` = the config's ``imu.noise_seed`` reproduces
    ``imu0/data.csv``).  Lets one rendered sequence be run with several IMU noise draws, as VIO
    papers average several runs."""
    from .storage import _read_manifest, _sequence_record

    d = Path(sequence_dir)
    man = _read_manifest(d.parent)
    rec = _sequence_record(d)
    if rec.get("trajectory"):
        raise DatasetError(
            f"{d / 'sequence.json'}: a semi-real sequence (real IMU along {rec['trajectory']}): "
            "its IMU cannot be resimulated"
        )
    cfg = config_from_dict(DatasetConfig, man["config"]).sequence
    if cfg.imu is None:
        raise DatasetError(f"{d.parent / 'manifest.json'}: the dataset was made without an IMU config")
    seed = np.random.SeedSequence(rec["seed"])
    traj = generate_motion(cfg, seed)
    assert isinstance(traj, RigTrajectory)
    return _imu_along(traj, cfg.imu, seed, noise_seed)


def generate_vi_sequence(
    cfg: SequenceConfig, seed: "int | np.random.SeedSequence", noise_seed: int | None = None
) -> VISequence:
    """Render a sequence along the rig's spline and simulate its IMU; deterministic in both seeds.

    ``cfg.imu`` (``ImuConfig()`` if None) sets rates, noise and extrinsic; ``noise_seed`` overrides
    ``cfg.imu.noise_seed``: the frames depend on ``seed`` only, the IMU noise on both.
    """
    imu_cfg = cfg.imu if cfg.imu is not None else ImuConfig()
    cfg = dataclasses.replace(cfg, imu=imu_cfg)
    seq, traj = generate_sequence_and_motion(cfg, seed)
    assert isinstance(traj, RigTrajectory)
    imu = _imu_along(traj, imu_cfg, seed, noise_seed)
    t_rel = traj.imu_times_ns()
    state = traj.spline.evaluate(t_rel * 1e-9)
    start = int(imu_cfg.start_time_ns)
    return VISequence(
        sequence=seq,
        cam_t_ns=traj.camera_times_ns() + start,
        imu=imu,
        T_world_imu=make_pose(state.R_world_body, state.p_world),
        v_world=state.v_world,
        T_imu_cam=traj.T_imu_cam,
        imu_config=imu_cfg,
        trajectory=traj,
    )
