"""Write synthetic visual-inertial sequences in the EuRoC ASL layout (see :mod:`data_gen.euroc`).

Floats are written with Python's shortest round-trip repr, so a reader gets back exactly the
float64 values that were generated (quaternions excepted: a rotation matrix goes through one).
The body frame is the IMU: imu0's ``T_BS`` is the identity and cam0's is ``T_imu_cam``.  Frames
are stored as 8-bit RGB PNGs named by their timestamp (EuRoC's own are mono; any reader that asks
for greyscale gets the luminance).  Every file is written atomically, and ``sequence.json`` (the
checksums, written last) marks a finished sequence as in :mod:`data_gen.storage`, so the dataset
loop resumes EuRoC output the same way.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from .config import DatasetConfig, ImuConfig
from .euroc import CAM_COLUMNS, EXTRA_DIR, IMU_COLUMNS, STATE_COLUMNS
from .gt import Tracks, compute_tracks
from .storage import _png_bytes, atomic_write, generate_dataset, write_arrays, write_record
from .visual_inertial import VISequence, generate_vi_sequence

LAYOUT = "euroc"
"""The manifest's ``layout`` value of EuRoC datasets."""


def _yaml_float(x: float) -> str:
    """Shortest round-trip repr, with a '.' in the mantissa (PyYAML reads ``1e-05`` as a string)."""
    r = repr(float(x))
    mantissa, e, exponent = r.partition("e")
    return f"{mantissa}.0e{exponent}" if e and "." not in mantissa else r


def _yaml_list(values) -> str:
    return "[" + ", ".join(_yaml_float(v) for v in np.ravel(values)) + "]"


def _yaml_T_BS(T: np.ndarray) -> str:
    rows = ",\n         ".join(", ".join(_yaml_float(v) for v in row) for row in np.asarray(T, np.float64))
    return f"T_BS:\n  cols: 4\n  rows: 4\n  data: [{rows}]\n"


def camera_sensor_yaml(
    K: np.ndarray,
    resolution: tuple[int, int],
    rate_hz: float,
    T_imu_cam: np.ndarray,
    distortion: np.ndarray = np.zeros(4),
    distortion_model: str = "radial-tangential",
) -> str:
    """cam0/sensor.yaml text (EuRoC keys; ``T_BS`` = camera-to-body = ``T_imu_cam``)."""
    return (
        "# General sensor definitions.\nsensor_type: camera\ncomment: data_gen synthetic pinhole camera\n\n"
        "# Sensor extrinsics wrt. the body-frame (body = imu0).\n" + _yaml_T_BS(T_imu_cam) + "\n"
        "# Camera specific definitions.\n"
        f"rate_hz: {_yaml_float(rate_hz)}\nresolution: [{int(resolution[0])}, {int(resolution[1])}]\n"
        "camera_model: pinhole\n"
        f"intrinsics: {_yaml_list([K[0, 0], K[1, 1], K[0, 2], K[1, 2]])} #fu, fv, cu, cv\n"
        f"distortion_model: {distortion_model}\ndistortion_coefficients: {_yaml_list(distortion)}\n"
    )


def imu_sensor_yaml(cfg: ImuConfig) -> str:
    """imu0/sensor.yaml text (EuRoC keys; the IMU is the body, so ``T_BS`` is the identity)."""
    return (
        "# data_gen simulated IMU\nsensor_type: imu\ncomment: data_gen simulated IMU (EuRoC-like noise)\n\n"
        "# Sensor extrinsics wrt. the body-frame.\n"
        + _yaml_T_BS(np.eye(4))
        + f"rate_hz: {_yaml_float(cfg.rate_hz)}\n\n"
        "# inertial sensor noise model parameters (static)\n"
        f"gyroscope_noise_density: {_yaml_float(cfg.gyro_noise_density)}     # [ rad / s / sqrt(Hz) ]\n"
        f"gyroscope_random_walk: {_yaml_float(cfg.gyro_random_walk)}       # [ rad / s^2 / sqrt(Hz) ]\n"
        f"accelerometer_noise_density: {_yaml_float(cfg.accel_noise_density)}  # [ m / s^2 / sqrt(Hz) ]\n"
        f"accelerometer_random_walk: {_yaml_float(cfg.accel_random_walk)}    # [ m / s^3 / sqrt(Hz) ]\n"
    )


def _csv(header: str, t_ns: np.ndarray, values: np.ndarray) -> bytes:
    lines = [header]
    for t, row in zip(np.asarray(t_ns, np.int64).tolist(), np.asarray(values, np.float64).tolist()):
        lines.append(",".join([str(t), *map(repr, row)]))
    return ("\n".join(lines) + "\n").encode()


def state_rows(vi: VISequence) -> np.ndarray:
    """``(N, 16)`` ground-truth columns after the timestamp: p, q (w, x, y, z; w >= 0), v, b_w, b_a."""
    q = Rotation.from_matrix(vi.T_world_imu[:, :3, :3]).as_quat()  # x, y, z, w
    q = np.where(q[:, 3:] < 0, -q, q)
    return np.concatenate(
        [vi.T_world_imu[:, :3, 3], q[:, [3, 0, 1, 2]], vi.v_world, vi.imu.bias_gyro, vi.imu.bias_accel], 1
    )


def write_euroc(out: str | Path, vi: VISequence, tracks: Tracks | None = None) -> dict[str, str]:
    """Write ``out/mav0/...`` and, with ``tracks``, ``out/kltnet_extra/...``; returns ``{path: sha256}``.

    Paths are relative to ``out``.  ``sequence.json`` is not written (see :func:`write_euroc_sequence`).
    """
    out = Path(out)
    seq, cfg = vi.sequence, vi.imu_config
    files: dict[str, str] = {}

    def put(rel: str, data: bytes) -> None:
        files[rel] = atomic_write(out / rel, data)

    names = [f"{t}.png" for t in vi.cam_t_ns.tolist()]
    for name, frame in zip(names, seq.frames):
        put(f"mav0/cam0/data/{name}", _png_bytes(frame))
    cam_rows = [",".join(CAM_COLUMNS)] + [f"{t},{n}" for t, n in zip(vi.cam_t_ns.tolist(), names)]
    put("mav0/cam0/data.csv", ("\n".join(cam_rows) + "\n").encode())
    H, W = seq.depth.shape[1:]
    put("mav0/cam0/sensor.yaml", camera_sensor_yaml(seq.K, (W, H), cfg.camera_rate_hz, vi.T_imu_cam).encode())
    put("mav0/imu0/data.csv", _csv(",".join(IMU_COLUMNS), vi.imu.t_ns, np.concatenate([vi.imu.gyro, vi.imu.accel], 1)))
    put("mav0/imu0/sensor.yaml", imu_sensor_yaml(cfg).encode())
    # EuRoC separates this file's header with ", " (unlike the sensor files); readers accept both.
    put("mav0/state_groundtruth_estimate0/data.csv", _csv(", ".join(STATE_COLUMNS), vi.imu.t_ns, state_rows(vi)))
    if tracks is not None:
        files.update(write_arrays(out, seq, tracks, prefix=f"{EXTRA_DIR}/"))
    return files


def _with_imu(cfg: DatasetConfig) -> DatasetConfig:
    """``cfg`` with the default IMU if it has none (EuRoC output always carries one)."""
    if cfg.sequence.imu is not None:
        return cfg
    return dataclasses.replace(cfg, sequence=dataclasses.replace(cfg.sequence, imu=ImuConfig()))


def _generate_and_write(
    out: Path,
    cfg: DatasetConfig,
    seed: "int | np.random.SeedSequence",
    noise_seed: int | None,
    meta: dict,
) -> tuple[VISequence, dict[str, str]]:
    """Generate, compute GT tracks, write; adds ``frames``/``tracks`` to ``meta``; ``sequence.json`` last."""
    vi = generate_vi_sequence(cfg.sequence, seed, noise_seed)
    tracks = compute_tracks(vi.sequence, cfg.tracks)
    meta.update(frames=len(vi.sequence), tracks=int(tracks.points_world.shape[0]))
    if noise_seed is not None:
        meta["noise_seed"] = int(noise_seed)
    files = write_euroc(out, vi, tracks)
    write_record(out, meta, files)
    return vi, files


def write_euroc_sequence(
    out: str | Path,
    cfg: DatasetConfig,
    seed: "int | np.random.SeedSequence",
    noise_seed: int | None = None,
) -> VISequence:
    """Generate one visual-inertial sequence (``cfg.sequence``, default IMU if it has none) with GT
    tracks (``cfg.tracks``) and write it to ``out`` in the EuRoC layout plus ``kltnet_extra/`` and
    ``sequence.json``; returns what was written.  ``noise_seed`` overrides ``cfg``'s IMU noise seed."""
    ss = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
    meta = dict(seed=[int(x) for x in np.atleast_1d(ss.entropy)])
    return _generate_and_write(Path(out), _with_imu(cfg), ss, noise_seed, meta)[0]


def _write_one(seq_dir: Path, cfg: DatasetConfig, seed: np.random.SeedSequence, meta: dict) -> dict[str, str]:
    return _generate_and_write(seq_dir, cfg, seed, None, meta)[1]


def write_euroc_dataset(
    root: str | Path,
    cfg: DatasetConfig,
    preset: str = "custom",
    progress: Callable[[int, int], None] | None = None,
) -> list[str]:
    """:func:`data_gen.write_dataset` in the EuRoC layout: ``root/seq_00000/mav0/...`` per sequence."""
    return generate_dataset(root, _with_imu(cfg), _write_one, LAYOUT, preset, progress)
