"""Semi-real visual-inertial sequences: data_gen frames rendered along a real trajectory, paired
with the real IMU samples recorded on it.

A EuRoC folder with ``imu0`` and a 17-column ground truth (``state_groundtruth_estimate0`` or
``gt0``), without images, gives the motion: real trajectory, real IMU noise, biases and timing.
Frames are rendered at the ground-truth stamps that fall at the camera rate (every second row of
EuRoC's 40 Hz ground truth for 20 Hz frames), so each frame's pose *is* a ground-truth row (no
interpolation); depth and GT tracks come from the rendered scene as for any data_gen sequence.

Written in the EuRoC layout (:mod:`data_gen.euroc_write`): ``imu0/data.csv`` and
``state_groundtruth_estimate0/data.csv`` hold the source rows of the rendered span verbatim (the
IMU from ``IMU_MARGIN_S`` before the first frame to as long after the last), ``imu0/sensor.yaml``
is the source's (EuRoC's ADIS16448 model, :data:`EUROC_IMU`, where the source's is empty), cam0's extrinsic is the
EuRoC MAV's (:data:`EUROC_CAM0_T_BS`), so the camera looks
where the real one did.  The scene is a data_gen room that encloses the trajectory with
``ROOM_MARGIN_M`` to spare, in the trajectory's own (z-up, gravity -z) world.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

import numpy as np

from . import camera_path as cp
from .config import DatasetConfig, ImuConfig
from .euroc import (
    CAM_COLUMNS,
    EXTRA_DIR,
    IMU_COLUMNS,
    STATE_COLUMNS,
    EurocError,
    _floats,
    _mav0,
    _read_csv,
    _read_yaml,
    _timestamps,
)
from .euroc_write import camera_sensor_yaml, imu_sensor_yaml
from .gt import compute_tracks
from .readers import quaternion_to_rotation
from .scene import build_scene
from .sequence import render_sequence
from .storage import _png_bytes, atomic_write, generate_dataset, write_arrays, write_record

LAYOUT = "euroc"

EUROC_CAM0_T_BS = np.array(
    [
        [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975],
        [0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768],
        [-0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949],
        [0.0, 0.0, 0.0, 1.0],
    ]
)
"""cam0-to-body transform of the EuRoC MAV (its ``cam0/sensor.yaml``; the body is imu0)."""

EUROC_IMU = ImuConfig(
    rate_hz=200.0,
    gyro_noise_density=1.6968e-4,
    gyro_random_walk=1.9393e-5,
    accel_noise_density=2.0e-3,
    accel_random_walk=3.0e-3,
)
"""The EuRoC MAV's ADIS16448 noise model (its ``imu0/sensor.yaml``), for sources whose yaml is empty."""

IMU_MARGIN_S = 0.1
"""IMU rows kept before the first and after the last frame."""
ROOM_MARGIN_M = np.array([1.5, 1.5, 0.8])
"""Room walls this far beyond the trajectory's bounding box (x, y; z above, floor below)."""


@dataclasses.dataclass(frozen=True)
class RealMotion:
    """What a EuRoC folder without images holds: IMU and full ground-truth state, and the raw rows."""

    root: Path
    imu_t_ns: np.ndarray
    gt_t_ns: np.ndarray
    gt_T_world_imu: np.ndarray
    imu_lines: list[str]
    """``imu0/data.csv``'s data lines, verbatim, in file order."""
    gt_lines: list[str]
    """The ground truth's data lines, verbatim."""
    imu_yaml: str
    """``imu0/sensor.yaml``'s text."""


def _gt_csv(mav0: Path) -> Path:
    for rel in ("state_groundtruth_estimate0/data.csv", "gt0/data.csv"):
        if (mav0 / rel).is_file():
            return mav0 / rel
    raise EurocError(f"{mav0}: no ground truth (state_groundtruth_estimate0/data.csv or gt0/data.csv)")


def _data_lines(path: Path) -> list[str]:
    return [ln for ln in path.read_text().splitlines()[1:] if ln.strip()]


def read_motion(path: str | Path) -> RealMotion:
    """The IMU and the 17-column ground truth of a EuRoC folder (images not needed)."""
    mav0 = _mav0(Path(path)) if (Path(path) / "mav0").is_dir() else Path(path)
    imu_csv = mav0 / "imu0" / "data.csv"
    n_imu, imu_rows, _ = _read_csv(imu_csv, IMU_COLUMNS)
    imu_t = _timestamps(imu_csv, n_imu, imu_rows)
    _floats(imu_csv, n_imu, imu_rows, slice(1, 7))  # every sample a number, or the error names the line
    yaml_path = mav0 / "imu0" / "sensor.yaml"
    if yaml_path.is_file() and yaml_path.read_text().strip():
        imu_yaml = _read_yaml(yaml_path)
        if not np.allclose(imu_yaml.transform(), np.eye(4)):
            raise EurocError(f"{yaml_path}: T_BS must be the identity (the ground truth is then the IMU's pose)")
        yaml_text = imu_yaml.text
    else:
        # Some published snippets ship an empty imu0/sensor.yaml; EuRoC's IMU is an ADIS16448.
        yaml_text = imu_sensor_yaml(EUROC_IMU)
    csv = _gt_csv(mav0)
    numbers, rows, _ = _read_csv(csv, STATE_COLUMNS)
    t = _timestamps(csv, numbers, rows)
    values = _floats(csv, numbers, rows, slice(1, 8))
    T = np.tile(np.eye(4), (len(t), 1, 1))
    T[:, :3, :3] = quaternion_to_rotation(values[:, [4, 5, 6, 3]])
    T[:, :3, 3] = values[:, :3]
    return RealMotion(mav0, imu_t, t, T, _data_lines(imu_csv), _data_lines(csv), yaml_text)


def frame_rows(motion: RealMotion, rate_hz: float, frames: int) -> np.ndarray:
    """Indices of the ground-truth rows rendered as frames: every ``k``-th row (``k`` = GT rate /
    camera rate), the first one ``IMU_MARGIN_S`` after the IMU starts, ``frames`` of them."""
    t = motion.gt_t_ns
    step = int(round(1e9 / rate_hz / float(np.median(np.diff(t)))))
    if step < 1:
        raise EurocError(
            f"{motion.root}: ground truth at {1e9 / np.median(np.diff(t)):.1f} Hz is slower than "
            f"the {rate_hz:g} Hz camera"
        )
    margin = int(IMU_MARGIN_S * 1e9)
    ok = (t >= motion.imu_t_ns[0] + margin) & (t <= motion.imu_t_ns[-1] - margin)
    first = int(np.flatnonzero(ok)[0]) if ok.any() else None
    if first is None:
        raise EurocError(f"{motion.root}: the ground truth does not overlap the IMU")
    rows = np.arange(first, len(t), step)
    rows = rows[ok[rows]][:frames]
    if len(rows) < frames:
        raise EurocError(
            f"{motion.root}: IMU and ground truth overlap for {len(rows)} frames at {rate_hz:g} Hz, {frames} asked"
        )
    return rows


def render_along(motion: RealMotion, cfg: DatasetConfig, seed: np.random.SeedSequence):
    """``(Sequence, frame stamps (T,), T_imu_cam)``: a room around the trajectory, rendered at the
    ground-truth rows of :func:`frame_rows` (photometry as ``cfg`` says; no motion blur)."""
    scfg = cfg.sequence
    rate = scfg.imu.camera_rate_hz if scfg.imu is not None else 20.0
    rows = frame_rows(motion, rate, scfg.frames)
    T_imu_cam = EUROC_CAM0_T_BS
    T_world_cam = motion.gt_T_world_imu[rows] @ T_imu_cam
    rng = np.random.default_rng(seed)
    # The room in the trajectory's own world: build around positions shifted to [0, extent].
    span = (motion.gt_t_ns >= motion.gt_t_ns[rows[0]]) & (motion.gt_t_ns <= motion.gt_t_ns[rows[-1]])
    pos = motion.gt_T_world_imu[span, :3, 3]
    lo = pos.min(0) - ROOM_MARGIN_M
    lo[2] = min(lo[2], 0.0)
    extent = pos.max(0) + ROOM_MARGIN_M - lo
    scene = build_scene(scfg.scene, extent, pos - lo, rng)
    scene = dataclasses.replace(scene, origin=scene.origin + lo)
    K = cp.intrinsics_for(scfg.render.width, scfg.render.height, rng.uniform(*scfg.camera.hfov))
    seq = render_sequence(scene, K, T_world_cam, scfg, rng)
    return seq, motion.gt_t_ns[rows], T_imu_cam


def write_semireal(
    out: Path, motion: RealMotion, cfg: DatasetConfig, seed: np.random.SeedSequence, meta: dict
) -> dict[str, str]:
    """Render and write one semi-real sequence to ``out`` (EuRoC layout, ``kltnet_extra/``,
    ``sequence.json`` last); returns ``{path: sha256}``."""
    seq, cam_t, T_imu_cam = render_along(motion, cfg, seed)
    tracks = compute_tracks(seq, cfg.tracks)
    files: dict[str, str] = {}

    def put(rel: str, data: bytes) -> None:
        files[rel] = atomic_write(out / rel, data)

    names = [f"{t}.png" for t in cam_t.tolist()]
    for name, frame in zip(names, seq.frames):
        put(f"mav0/cam0/data/{name}", _png_bytes(frame))
    put(
        "mav0/cam0/data.csv",
        ("\n".join([",".join(CAM_COLUMNS)] + [f"{t},{n}" for t, n in zip(cam_t.tolist(), names)]) + "\n").encode(),
    )
    H, W = seq.depth.shape[1:]
    rate = cfg.sequence.imu.camera_rate_hz if cfg.sequence.imu is not None else 20.0
    put("mav0/cam0/sensor.yaml", camera_sensor_yaml(seq.K, (W, H), rate, T_imu_cam).encode())
    margin = int(IMU_MARGIN_S * 1e9)
    keep = (motion.imu_t_ns >= cam_t[0] - margin) & (motion.imu_t_ns <= cam_t[-1] + margin)
    imu_lines = [ln for ln, k in zip(motion.imu_lines, keep) if k]
    put("mav0/imu0/data.csv", ("\n".join([",".join(IMU_COLUMNS)] + imu_lines) + "\n").encode())
    put("mav0/imu0/sensor.yaml", motion.imu_yaml.encode())
    gkeep = (motion.gt_t_ns >= cam_t[0] - margin) & (motion.gt_t_ns <= cam_t[-1] + margin)
    gt_lines = [ln for ln, k in zip(motion.gt_lines, gkeep) if k]
    put("mav0/state_groundtruth_estimate0/data.csv", ("\n".join([", ".join(STATE_COLUMNS)] + gt_lines) + "\n").encode())
    files.update(write_arrays(out, seq, tracks, prefix=f"{EXTRA_DIR}/"))
    meta.update(frames=len(seq), tracks=int(tracks.points_world.shape[0]), trajectory=str(motion.root.parent))
    write_record(out, meta, files)
    return files


def write_semireal_dataset(
    root: str | Path,
    cfg: DatasetConfig,
    trajectory: str | Path,
    preset: str = "custom",
    progress: Callable[[int, int], None] | None = None,
) -> list[str]:
    """``cfg.sequences`` semi-real sequences along ``trajectory`` (each its own scene and photometry)."""
    motion = read_motion(trajectory)
    for rec in sorted(Path(root).glob("seq_*/sequence.json")):
        import json

        made = json.loads(rec.read_text()).get("trajectory")
        if made != str(motion.root.parent):
            raise EurocError(f"{rec}: made along {made!r}, not {str(motion.root.parent)!r}; use a new --out")

    def write_one(seq_dir: Path, cfg: DatasetConfig, seed: np.random.SeedSequence, meta: dict) -> dict[str, str]:
        return write_semireal(seq_dir, motion, cfg, seed, meta)

    return generate_dataset(root, cfg, write_one, LAYOUT, preset, progress)
