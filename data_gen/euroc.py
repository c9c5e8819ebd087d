"""The EuRoC ASL layout (also TUM-VI's "euroc" export): format constants and a strict reader.

One sequence::

    SEQ/mav0/cam0/data/<timestamp_ns>.png            frames (EuRoC: 8-bit mono; data_gen: 8-bit RGB)
    SEQ/mav0/cam0/data.csv                           #timestamp [ns],filename
    SEQ/mav0/cam0/sensor.yaml                        rate_hz, resolution, camera_model (pinhole),
                                                     intrinsics [fu, fv, cu, cv], distortion_model,
                                                     distortion_coefficients, T_BS (camera-to-body)
    SEQ/mav0/imu0/data.csv                           #timestamp [ns], w_RS_S xyz [rad s^-1], a_RS_S xyz [m s^-2]
    SEQ/mav0/imu0/sensor.yaml                        rate_hz, noise densities and random walks, T_BS
    SEQ/mav0/state_groundtruth_estimate0/data.csv    timestamp, p_RS_R xyz, q_RS wxyz, v_RS_R xyz,
                                                     b_w_RS_S xyz, b_a_RS_S xyz
    SEQ/mav0/mocap0/data.csv                         (TUM-VI, instead) timestamp, p_RS_R xyz, q_RS wxyz
    SEQ/kltnet_extra/                                data_gen only: depth, K, T_world_cam and GT tracks
                                                     (the arrays of :mod:`data_gen.storage`)

Frames: ``S`` = sensor, ``R`` = world, ``B`` = body.  ``T_BS`` is the sensor-to-body transform; the
body is the IMU when imu0's ``T_BS`` is the identity (EuRoC, data_gen), and in general
``T_imu_cam = T_BS(imu0)^-1 T_BS(cam0)``.  Ground truth is the body pose in the world, returned as
``T_world_imu`` (so also moved to the IMU if imu0's ``T_BS`` is not the identity).  Camera intrinsics
follow OpenCV/Kalibr: pixel centres at integers (DESIGN.md).

Bad input raises :class:`EurocError` naming the file (and line, where there is one): a missing
imu0, non-increasing timestamps, too few columns, a ``rate_hz`` the timestamps contradict.
"""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import cv2
import numpy as np
import yaml
from jaxtyping import Float, Int, UInt8

from .distortion import DistortionModel, canonical_distortion_model, undistort_points
from .gt import Tracks
from .readers import quaternion_to_rotation
from .sequence import Sequence
from .storage import DatasetError, _load_npy, load_track_arrays

CAM_COLUMNS = ("#timestamp [ns]", "filename")
IMU_COLUMNS = (
    "#timestamp [ns]",
    "w_RS_S_x [rad s^-1]",
    "w_RS_S_y [rad s^-1]",
    "w_RS_S_z [rad s^-1]",
    "a_RS_S_x [m s^-2]",
    "a_RS_S_y [m s^-2]",
    "a_RS_S_z [m s^-2]",
)
STATE_COLUMNS = (
    "#timestamp",
    "p_RS_R_x [m]",
    "p_RS_R_y [m]",
    "p_RS_R_z [m]",
    "q_RS_w []",
    "q_RS_x []",
    "q_RS_y []",
    "q_RS_z []",
    "v_RS_R_x [m s^-1]",
    "v_RS_R_y [m s^-1]",
    "v_RS_R_z [m s^-1]",
    "b_w_RS_S_x [rad s^-1]",
    "b_w_RS_S_y [rad s^-1]",
    "b_w_RS_S_z [rad s^-1]",
    "b_a_RS_S_x [m s^-2]",
    "b_a_RS_S_y [m s^-2]",
    "b_a_RS_S_z [m s^-2]",
)
"""The columns of state_groundtruth_estimate0/data.csv (EuRoC writes them separated by ", ")."""
MOCAP_COLUMNS = STATE_COLUMNS[:8]
"""TUM-VI's mocap0/data.csv: pose only."""
EXTRA_DIR = "kltnet_extra"
"""Side folder of data_gen's extras (depth, GT tracks) beside ``mav0``."""
RATE_TOLERANCE = 0.1
"""Largest relative disagreement between a sensor.yaml ``rate_hz`` and the median timestamp spacing."""


class EurocError(DatasetError):
    """A malformed EuRoC sequence; the message starts with ``file`` or ``file:line``."""


@dataclasses.dataclass(frozen=True)
class EurocCalibration:
    """Camera intrinsics, camera-IMU extrinsic and IMU noise model of one sequence."""

    K: Float[np.ndarray, "3 3"]
    """Pinhole intrinsics (pixel centres at integers)."""
    distortion: Float[np.ndarray, " D"]
    """Distortion coefficients (radtan: k1, k2, p1, p2[, k3]; equidistant: k1..k4)."""
    distortion_model: DistortionModel
    """``"radtan"``, ``"equidistant"`` or ``"none"``."""
    resolution: tuple[int, int]
    """Image ``(width, height)``."""
    camera_rate_hz: float
    """Nominal frame rate (sensor.yaml)."""
    T_imu_cam: Float[np.ndarray, "4 4"]
    """Camera-to-IMU transform."""
    imu_rate_hz: float
    """Nominal IMU rate (sensor.yaml)."""
    gyro_noise_density: float
    """rad/s/sqrt(Hz)."""
    gyro_random_walk: float
    """rad/s^2/sqrt(Hz)."""
    accel_noise_density: float
    """m/s^2/sqrt(Hz)."""
    accel_random_walk: float
    """m/s^3/sqrt(Hz)."""

    def undistort(self, points: Float[np.ndarray, "N 2"], normalized: bool = False) -> Float[np.ndarray, "N 2"]:
        """Undistorted pixels (or normalised coordinates) of distorted pixels ``points``."""
        return undistort_points(points, self.K, self.distortion, self.distortion_model, normalized=normalized)


@dataclasses.dataclass(frozen=True)
class EurocSequence:
    """A EuRoC-layout sequence; frames are loaded on demand (:meth:`frame`, :meth:`frames`)."""

    root: Path
    """The ``mav0`` directory."""
    cam_t_ns: Int[np.ndarray, " T"]
    """Frame timestamps (int64 ns)."""
    image_paths: tuple[Path, ...]
    """Frame files, in timestamp order."""
    imu_t_ns: Int[np.ndarray, " N"]
    """IMU timestamps (int64 ns)."""
    gyro: Float[np.ndarray, "N 3"]
    """Angular velocity (rad/s, IMU frame)."""
    accel: Float[np.ndarray, "N 3"]
    """Specific force (m/s^2, IMU frame)."""
    gt_t_ns: Int[np.ndarray, " M"]
    """Ground-truth timestamps (empty if the sequence has none)."""
    gt_T_world_imu: Float[np.ndarray, "M 4 4"]
    """Ground-truth IMU-to-world poses."""
    gt_v_world: Float[np.ndarray, "M 3"]
    """Ground-truth velocity (m/s, world); NaN for pose-only ground truth (8 columns)."""
    gt_bias_gyro: Float[np.ndarray, "M 3"]
    """Ground-truth gyroscope bias (rad/s); NaN for pose-only ground truth."""
    gt_bias_accel: Float[np.ndarray, "M 3"]
    """Ground-truth accelerometer bias (m/s^2); NaN for pose-only ground truth."""
    calib: EurocCalibration
    """Intrinsics, extrinsic and IMU noise model."""

    @property
    def K(self) -> np.ndarray:
        return self.calib.K

    @property
    def distortion(self) -> np.ndarray:
        return self.calib.distortion

    @property
    def distortion_model(self) -> str:
        return self.calib.distortion_model

    @property
    def T_imu_cam(self) -> np.ndarray:
        return self.calib.T_imu_cam

    @property
    def has_full_state(self) -> bool:
        """Whether the ground truth holds velocity and biases (17 columns), not only poses."""
        return len(self.gt_t_ns) > 0 and bool(np.all(np.isfinite(self.gt_v_world)))

    @property
    def extra_dir(self) -> Path | None:
        """data_gen's side folder (depth, GT tracks) if the sequence has one."""
        d = self.root.parent / EXTRA_DIR
        return d if d.is_dir() else None

    def __len__(self) -> int:
        return len(self.cam_t_ns)

    def frame(self, i: int, gray: bool = False) -> UInt8[np.ndarray, "H W ..."]:
        """Frame ``i`` as uint8 ``(H, W, 3)`` RGB, or ``(H, W)`` (mono files, or ``gray``).

        16-bit files (TUM-VI's ``*_16`` exports) are scaled to 8 bits (``round(v / 257)``).
        """
        path = self.image_paths[i]
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise EurocError(f"{path}: missing or not a readable image")
        if img.dtype == np.uint16:
            img = np.round(img / 257.0).astype(np.uint8)
        if img.ndim == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB if img.shape[2] == 4 else cv2.COLOR_BGR2RGB)
        if gray and img.ndim == 3:
            img = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
        return img

    def frames(self, gray: bool = False) -> UInt8[np.ndarray, "T H W ..."]:
        """Every frame, stacked."""
        return np.stack([self.frame(i, gray) for i in range(len(self))])


# ---------------------------------------------------------------------------------------------
# CSV and YAML parsing with file:line errors


def _read_csv(
    path: Path, columns: tuple[str, ...], min_columns: int | None = None
) -> tuple[list[int], list[list[str]], int]:
    """Rows of a EuRoC csv: (line numbers, fields, column count).

    The header must name ``len(columns)`` columns (at least ``min_columns`` if given, and then the
    header's count is used); blank lines are skipped.
    """
    if not path.is_file():
        raise EurocError(f"{path}: missing")
    lines = path.read_text().splitlines()
    need = len(columns) if min_columns is None else min_columns
    if not lines or not lines[0].lstrip().startswith("#"):
        raise EurocError(f"{path}:1: expected a '#' header line naming {need} columns ({','.join(columns[:need])})")
    header = [c.strip() for c in lines[0].split(",")]
    if len(header) < need:
        raise EurocError(
            f"{path}:1: header has {len(header)} columns, expected {need}: missing "
            f"{', '.join(columns[len(header) : need])}"
        )
    ncol = len(header) if min_columns is not None else need
    numbers, rows = [], []
    for n, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        fields = [f.strip() for f in line.split(",")]
        if len(fields) < ncol:
            raise EurocError(f"{path}:{n}: expected {ncol} columns ({','.join(columns[:ncol])}), got {len(fields)}")
        numbers.append(n)
        rows.append(fields[:ncol])
    if not rows:
        raise EurocError(f"{path}: no data rows")
    return numbers, rows, ncol


def _timestamps(path: Path, numbers: list[int], rows: list[list[str]]) -> np.ndarray:
    t = np.empty(len(rows), np.int64)
    for k, (n, row) in enumerate(zip(numbers, rows)):
        try:
            t[k] = int(row[0])
        except ValueError:
            raise EurocError(f"{path}:{n}: timestamp {row[0]!r} is not an integer (nanoseconds)") from None
        if k and t[k] <= t[k - 1]:
            raise EurocError(
                f"{path}:{n}: timestamp {t[k]} is not after the previous row's {t[k - 1]} "
                f"(line {numbers[k - 1]}): timestamps must increase"
            )
    return t


def _floats(path: Path, numbers: list[int], rows: list[list[str]], cols: slice) -> np.ndarray:
    try:
        return np.array([[float(x) for x in row[cols]] for row in rows], np.float64)
    except ValueError:
        for n, row in zip(numbers, rows):
            for x in row[cols]:
                try:
                    float(x)
                except ValueError:
                    raise EurocError(f"{path}:{n}: {x!r} is not a number") from None
        raise


def _key_line(text: str, key: str) -> int:
    m = re.search(rf"^\s*{re.escape(key)}\s*:", text, re.MULTILINE)
    return text.count("\n", 0, m.start()) + 1 if m else 0


@dataclasses.dataclass(frozen=True)
class _Yaml:
    path: Path
    text: str
    data: dict

    def where(self, key: str) -> str:
        line = _key_line(self.text, key)
        return f"{self.path}:{line}" if line else str(self.path)

    def get(self, key: str, default=None, required: bool = True):
        if key not in self.data:
            if required:
                raise EurocError(f"{self.path}: missing key {key!r}")
            return default
        return self.data[key]

    def number(self, key: str) -> float:
        try:
            return float(self.get(key))
        except (TypeError, ValueError):
            raise EurocError(f"{self.where(key)}: {key} must be a number, got {self.data[key]!r}") from None

    def numbers(self, key: str, count: int | tuple[int, ...]) -> np.ndarray:
        try:
            v = np.asarray([float(x) for x in self.get(key)], np.float64)
        except (TypeError, ValueError):
            raise EurocError(f"{self.where(key)}: {key} must be a list of numbers, got {self.data[key]!r}") from None
        counts = (count,) if isinstance(count, int) else count
        if len(v) not in counts:
            raise EurocError(f"{self.where(key)}: {key} needs {' or '.join(map(str, counts))} numbers, got {len(v)}")
        return v

    def transform(self, key: str = "T_BS") -> np.ndarray:
        block = self.get(key, required=False)
        if block is None:
            return np.eye(4)
        data = block.get("data") if isinstance(block, dict) else block
        try:
            T = np.asarray([float(x) for x in np.ravel(np.asarray(data, dtype=object))], np.float64).reshape(4, 4)
        except (TypeError, ValueError):
            raise EurocError(
                f"{self.where(key)}: {key} must hold a 4x4 matrix (rows: 4, cols: 4, data: [16 numbers])"
            ) from None
        if not np.allclose(T[3], [0, 0, 0, 1]) or not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-5):
            raise EurocError(f"{self.where(key)}: {key} is not a rigid transform")
        return T


def _read_yaml(path: Path) -> _Yaml:
    if not path.is_file():
        raise EurocError(f"{path}: missing")
    text = path.read_text()
    # OpenCV-style files start with "%YAML:1.0", which is not a directive PyYAML accepts.
    body = re.sub(r"^%YAML:?\s*1\.0[^\n]*\n", "", text)
    try:
        data = yaml.safe_load(body)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        raise EurocError(f"{path}:{mark.line + 1 if mark else '?'}: not valid YAML ({e})") from None
    if not isinstance(data, dict):
        raise EurocError(f"{path}: expected a YAML mapping of sensor keys")
    return _Yaml(path, text, data)


def _check_rate(sensor: _Yaml, t_ns: np.ndarray, csv: Path) -> float:
    rate = sensor.number("rate_hz")
    if rate <= 0:
        raise EurocError(f"{sensor.where('rate_hz')}: rate_hz must be positive, got {rate}")
    if len(t_ns) > 1:
        spacing = float(np.median(np.diff(t_ns)))
        if abs(spacing * rate * 1e-9 - 1.0) > RATE_TOLERANCE:
            raise EurocError(
                f"{sensor.where('rate_hz')}: rate_hz {rate:g} disagrees with {csv}: median "
                f"timestamp spacing {spacing:.0f} ns ({1e9 / spacing:.3f} Hz)"
            )
    return rate


# ---------------------------------------------------------------------------------------------
# The reader


def _mav0(path: Path) -> Path:
    if (path / "mav0").is_dir():
        return path / "mav0"
    if (path / "cam0").is_dir() or path.name == "mav0":
        return path
    raise EurocError(f"{path}: not a EuRoC sequence (no mav0/ or cam0/ inside)")


def _read_camera(mav0: Path) -> tuple[np.ndarray, tuple[Path, ...], _Yaml]:
    csv = mav0 / "cam0" / "data.csv"
    numbers, rows, _ = _read_csv(csv, CAM_COLUMNS)
    t = _timestamps(csv, numbers, rows)
    paths = []
    for n, row in zip(numbers, rows):
        p = mav0 / "cam0" / "data" / row[1]
        if not p.is_file():
            raise EurocError(f"{csv}:{n}: image {p} is missing")
        paths.append(p)
    return t, tuple(paths), _read_yaml(mav0 / "cam0" / "sensor.yaml")


def _read_imu(mav0: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, _Yaml]:
    if not (mav0 / "imu0").is_dir():
        raise EurocError(f"{mav0 / 'imu0'}: missing (a EuRoC sequence needs imu0/data.csv and imu0/sensor.yaml)")
    csv = mav0 / "imu0" / "data.csv"
    numbers, rows, _ = _read_csv(csv, IMU_COLUMNS)
    t = _timestamps(csv, numbers, rows)
    values = _floats(csv, numbers, rows, slice(1, 7))
    return t, values[:, :3], values[:, 3:], _read_yaml(mav0 / "imu0" / "sensor.yaml")


def _read_ground_truth(mav0: Path, T_body_imu: np.ndarray, gt_csv: str | Path | None = None) -> tuple[np.ndarray, ...]:
    state = mav0 / "state_groundtruth_estimate0" / "data.csv"
    mocap = mav0 / "mocap0" / "data.csv"
    if gt_csv is not None:
        csv = Path(gt_csv)
    elif state.is_file():
        csv = state
    elif mocap.is_file():
        csv = mocap
    else:
        empty = np.zeros((0, 3))
        return np.zeros(0, np.int64), np.zeros((0, 4, 4)), empty, empty, empty
    # Pose-only ground truth (8 columns: EuRoC's original V1_01 file, TUM-VI's mocap0, many
    # converted files) or the full 17-column state; anything in between is malformed.
    numbers, rows, ncol = _read_csv(csv, STATE_COLUMNS, min_columns=len(MOCAP_COLUMNS))
    if len(MOCAP_COLUMNS) < ncol < len(STATE_COLUMNS):
        raise EurocError(
            f"{csv}:1: header has {ncol} columns, expected {len(MOCAP_COLUMNS)} (pose) or "
            f"{len(STATE_COLUMNS)} (pose, velocity, biases)"
        )
    t = _timestamps(csv, numbers, rows)
    values = _floats(csv, numbers, rows, slice(1, min(ncol, len(STATE_COLUMNS))))
    if values.shape[1] < len(STATE_COLUMNS) - 1:
        values = np.concatenate([values[:, :7], np.full((len(t), 9), np.nan)], 1)
    T = np.tile(np.eye(4), (len(t), 1, 1))
    T[:, :3, :3] = quaternion_to_rotation(values[:, [4, 5, 6, 3]])  # file order w, x, y, z
    T[:, :3, 3] = values[:, :3]
    return t, T @ T_body_imu, values[:, 7:10], values[:, 10:13], values[:, 13:16]


def _calibration(cam: _Yaml, imu: _Yaml, cam_rate: float, imu_rate: float) -> EurocCalibration:
    model = str(cam.get("camera_model")).strip().lower()
    if model != "pinhole":
        raise EurocError(f"{cam.where('camera_model')}: camera_model {model!r} is not supported (pinhole only)")
    fu, fv, cu, cv = cam.numbers("intrinsics", 4)
    try:
        dist_model = canonical_distortion_model(cam.get("distortion_model"))
    except ValueError as e:
        raise EurocError(f"{cam.where('distortion_model')}: {e}") from None
    counts = {"radtan": (4, 5, 8), "equidistant": (4,), "none": (0, 4, 5)}[dist_model]
    dist = cam.numbers("distortion_coefficients", counts)
    width, height = (int(x) for x in cam.numbers("resolution", 2))
    T_imu_cam = np.linalg.inv(imu.transform()) @ cam.transform()
    return EurocCalibration(
        K=np.array([[fu, 0.0, cu], [0.0, fv, cv], [0.0, 0.0, 1.0]]),
        distortion=dist,
        distortion_model=dist_model,
        resolution=(width, height),
        camera_rate_hz=cam_rate,
        T_imu_cam=T_imu_cam,
        imu_rate_hz=imu_rate,
        gyro_noise_density=imu.number("gyroscope_noise_density"),
        gyro_random_walk=imu.number("gyroscope_random_walk"),
        accel_noise_density=imu.number("accelerometer_noise_density"),
        accel_random_walk=imu.number("accelerometer_random_walk"),
    )


def read_euroc(path: str | Path, groundtruth: str | Path | None = None) -> EurocSequence:
    """A EuRoC / TUM-VI sequence (the folder holding ``mav0``, or ``mav0`` itself); strict, see module doc.

    Ground truth comes from ``groundtruth`` (a csv in the state or mocap layout, 8 or 17
    columns) when given, else ``state_groundtruth_estimate0/data.csv``, else ``mocap0/data.csv``.
    Pose-only files leave velocity and biases NaN (:attr:`EurocSequence.has_full_state`)."""
    mav0 = _mav0(Path(path))
    cam_t, images, cam_yaml = _read_camera(mav0)
    imu_t, gyro, accel, imu_yaml = _read_imu(mav0)
    cam_rate = _check_rate(cam_yaml, cam_t, mav0 / "cam0" / "data.csv")
    imu_rate = _check_rate(imu_yaml, imu_t, mav0 / "imu0" / "data.csv")
    calib = _calibration(cam_yaml, imu_yaml, cam_rate, imu_rate)
    gt_t, gt_T, gt_v, gt_bg, gt_ba = _read_ground_truth(mav0, imu_yaml.transform(), groundtruth)
    return EurocSequence(mav0, cam_t, images, imu_t, gyro, accel, gt_t, gt_T, gt_v, gt_bg, gt_ba, calib)


def load_extras(seq: EurocSequence) -> tuple[Sequence, Tracks]:
    """data_gen's RGB-D sequence (frames from cam0, depth and poses from ``kltnet_extra/``) and GT tracks."""
    extra = seq.extra_dir
    if extra is None:
        raise EurocError(f"{seq.root.parent / EXTRA_DIR}: missing (only data_gen sequences have depth and GT tracks)")
    frames = seq.frames()
    rgb = frames if frames.ndim == 4 else np.repeat(frames[..., None], 3, -1)
    rgbd = Sequence(
        rgb, _load_npy(extra / "depth.npy"), _load_npy(extra / "K.npy"), _load_npy(extra / "T_world_cam.npy")
    )
    return rgbd, load_track_arrays(extra)
