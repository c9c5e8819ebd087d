"""Frozen configuration dataclasses for scenes, camera paths, photometry, rendering, IMU and GT tracks.

Every quantity that shapes the generated data lives here (no magic numbers in the generators), so a
dataset is fully described by its :class:`DatasetConfig` plus a seed; the manifest stores both.
Lengths are metres, angles degrees unless a name says otherwise.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from typing import Any, Literal

Layout = Literal["room", "corridor"]
Motion = Literal["smooth", "slow", "rotation_burst"]
TextureSplit = Literal["train", "eval", "train_real"]


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    """A procedural scene: an enclosing room or corridor plus free-standing panels and boxes."""

    layouts: tuple[Layout, ...] = ("room", "corridor")
    """Enclosures drawn uniformly per sequence."""
    room_size_min: tuple[float, float, float] = (4.0, 4.0, 2.5)
    """Smallest room extent (x, y, z-up)."""
    room_size_max: tuple[float, float, float] = (9.0, 9.0, 3.5)
    """Largest room extent (x, y, z-up)."""
    corridor_width: tuple[float, float] = (1.8, 3.0)
    """Corridor width range."""
    corridor_length: tuple[float, float] = (10.0, 20.0)
    """Corridor length range (the corridor runs along x and is closed at both ends)."""
    n_panels: tuple[int, int] = (2, 6)
    """Free-standing double-sided panels (inclusive range)."""
    panel_size: tuple[float, float] = (0.4, 1.6)
    """Panel side length range."""
    n_boxes: tuple[int, int] = (1, 4)
    """Boxes (six quads each, inclusive range)."""
    box_size: tuple[float, float] = (0.3, 1.2)
    """Box side length range."""
    clearance: float = 0.5
    """Minimum distance between any object and the camera path, so the camera never enters one."""
    texture_split: TextureSplit = "train"
    """Which texture pool to draw from; train and eval pools are disjoint (held-out evaluation)."""
    texture_tile: tuple[float, float] = (0.6, 2.5)
    """Metres covered by one texture tile (textures repeat mirrored beyond it)."""
    low_texture: bool = False
    """Near-uniform walls with faint noise and only a few posters (the paper's corridor case)."""
    n_posters: tuple[int, int] = (1, 3)
    """Posters hung on the walls in the low-texture variant."""
    low_texture_noise: float = 3.0
    """Amplitude (grey levels) of the faint noise on low-texture walls."""
    texture_size: int = 256
    """Side of every texture slot in texels (power of two; mip levels halve it)."""
    texture_slots: int = 16
    """Textures per scene (fixed so the renderer compiles once)."""


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """Intrinsics and smooth random trajectories."""

    hfov: tuple[float, float] = (60.0, 90.0)
    """Horizontal field of view range (degrees); fx = fy, principal point at the image centre."""
    motions: tuple[Motion, ...] = ("smooth", "slow", "rotation_burst")
    """Motion variants drawn uniformly per sequence."""
    speed: tuple[float, float] = (0.02, 0.08)
    """Translation per frame (metres) for 'smooth' and 'rotation_burst'."""
    slow_speed: tuple[float, float] = (0.003, 0.012)
    """Translation per frame (metres) for 'slow'."""
    control_spacing: float = 1.0
    """Approximate path length between spline control points (metres)."""
    look_interval: int = 12
    """Frames between random viewing-direction knots of 'smooth'/'rotation_burst' paths (a longer
    interval turns the camera more slowly); 'slow' paths keep one target."""
    rotation_noise: float = 3.0
    """Amplitude (degrees) of smooth pitch/yaw/roll jitter on top of look-at."""
    burst_rate: tuple[float, float] = (3.0, 8.0)
    """Peak yaw rate (degrees per frame) during a rapid-rotation burst."""
    burst_frames: tuple[int, int] = (6, 16)
    """Length of a rapid-rotation burst (frames)."""
    wall_margin: float = 0.6
    """Minimum distance of the camera from the enclosing walls."""
    max_accel: float | None = None
    """If set, the speed along the path is lowered where it curves so that neither the centripetal
    nor the along-path acceleration exceeds this (metres per frame^2; 0.005 = 2 m/s^2 at 20 Hz):
    the camera slows into sharp turns and cusps instead of reversing at full speed, as a carried
    camera does.  None keeps the original constant-wobble speed (and the original presets' data)."""
    max_view_turn_deg: float | None = None
    """If set, consecutive viewing-direction knots differ by at most this yaw angle (degrees), so the
    interpolated direction never swings through the vertical (a near-instant half turn).  None
    keeps the original knots."""


@dataclasses.dataclass(frozen=True)
class SensorConfig:
    """A camera sensor beyond gain, gamma and Gaussian noise (``PhotometricConfig.sensor``; None
    there, the default, leaves it out, so the presets made before it render exactly as they did).
    Ranges are drawn once per sequence.

    Real cameras add signal-dependent (shot) noise to the read noise, darken towards the corners
    (vignetting), step their exposure (auto-exposure) and are often stored as JPEG."""

    shot_noise: tuple[float, float] = (0.02, 0.3)
    """Shot-noise coefficient ``k``: the noise variance is ``sigma_read^2 + k * I`` (I in grey
    levels; ``k`` ~ 255 / full-well electrons)."""
    vignetting: tuple[float, float] = (0.0, 0.35)
    """Relative darkening at the image corners: gain ``1 - v * (r / r_corner)^2``."""
    exposure_jump_prob: float = 0.02
    """Per-frame probability of an auto-exposure step, a jump of the gain by a factor from
    ``exposure_jump``."""
    exposure_jump: tuple[float, float] = (0.75, 1.33)
    jpeg_prob: float = 0.5
    """Probability that a sequence is JPEG-compressed, at a quality drawn from ``jpeg_quality``."""
    jpeg_quality: tuple[int, int] = (30, 95)


@dataclasses.dataclass(frozen=True)
class PhotometricConfig:
    """Per-frame illumination, sensor noise and motion blur (applied after rendering)."""

    gain: tuple[float, float] = (0.75, 1.25)
    """Range of the global gain (smooth random walk inside it)."""
    gain_step: float = 0.03
    """Standard deviation of the per-frame gain change."""
    gamma: tuple[float, float] = (0.85, 1.15)
    """Range of the per-frame gamma (smooth random walk inside it)."""
    gamma_step: float = 0.02
    """Standard deviation of the per-frame gamma change."""
    noise_sigma: tuple[float, float] = (0.5, 3.0)
    """Per-sequence range of Gaussian sensor-noise standard deviation (grey levels)."""
    motion_blur_prob: float = 0.3
    """Probability that a sequence has motion blur."""
    blur_samples: int = 3
    """Renders averaged per blurred frame (sub-exposure poses)."""
    exposure: tuple[float, float] = (0.3, 0.8)
    """Exposure as a fraction of the frame interval, for motion blur."""
    blur_ends: Literal["clip", "shrink"] = "clip"
    """Sub-exposures of the first and last frames: ``clip`` (the original presets) clamps their
    times into the sequence, so those frames average one-sidedly and their blur is off-centre
    from the GT pose; ``shrink`` narrows the exposure symmetrically there (mean time = frame
    time).  See :func:`data_gen.sequence.exposure_times`."""
    enabled: bool = True
    """False renders clean frames (no gain, gamma, noise or blur), e.g. for photometric tests."""
    sensor: SensorConfig | None = None
    """Shot noise, vignetting, exposure steps, JPEG; None: none of them."""


@dataclasses.dataclass(frozen=True)
class RenderConfig:
    """Image size and anti-aliasing."""

    width: int = 640
    """Image width in pixels."""
    height: int = 480
    """Image height in pixels."""
    supersample: int = 2
    """Sub-samples per pixel side (2 -> 2x2); depth is always exact at pixel centres."""
    near: float = 0.05
    """Near clipping distance (metres)."""
    max_quads: int = 96
    """Quads the renderer holds after culling (a static shape, so it compiles once)."""


@dataclasses.dataclass(frozen=True)
class ImuConfig:
    """A simulated IMU rigidly attached to the camera, and the C2 trajectory it needs.

    With an ImuConfig the sequence's camera poses come from a C2 spline through the random camera
    path (:mod:`data_gen.trajectory`) instead of the path itself, so images, depth, GT tracks and the
    IMU samples all describe one motion.  The IMU (body) frame is the camera frame turned by a small
    mounting rotation and shifted by a few centimetres (``T_imu_cam`` below): its axes are nearly the
    camera's (x right, y down, z forward), so a level camera at rest reads an accelerometer
    specific force of about ``(0, -9.81, 0)``.  Camera and IMU clocks agree (time offset 0).
    Noise densities default to EuRoC's ADIS16448 values (continuous time).
    """

    camera_rate_hz: float = 20.0
    """Camera frame rate; the frame period is rounded to whole nanoseconds."""
    rate_hz: float = 200.0
    """IMU sample rate; the sample period is rounded to whole nanoseconds."""
    knot_spacing: float = 0.05
    """Target spacing (seconds) of the spline's knots (adjusted so knots hit the first and last
    frame); the camera path is sampled there for the control poses."""
    cam_rotvec_deg: tuple[float, float, float] = (1.0, -2.0, 0.5)
    """Rotation of ``T_imu_cam`` (camera-to-IMU) as a rotation vector in degrees: a mounting error."""
    cam_translation: tuple[float, float, float] = (0.05, -0.01, 0.02)
    """Translation of ``T_imu_cam``: the camera centre in the IMU frame (metres)."""
    gravity: float = 9.81
    """Magnitude of gravity (m/s^2); it points along world -z (the world is z-up)."""
    gyro_noise_density: float = 1.7e-4
    """Gyroscope white noise (rad/s/sqrt(Hz)); discrete std ``density * sqrt(rate_hz)``."""
    accel_noise_density: float = 2.0e-3
    """Accelerometer white noise (m/s^2/sqrt(Hz)); discrete std ``density * sqrt(rate_hz)``."""
    gyro_random_walk: float = 1.9e-5
    """Gyroscope bias random walk (rad/s^2/sqrt(Hz)); per-sample step std ``walk / sqrt(rate_hz)``."""
    accel_random_walk: float = 3.0e-3
    """Accelerometer bias random walk (m/s^3/sqrt(Hz)); per-sample step std ``walk / sqrt(rate_hz)``."""
    gyro_bias_sigma: float = 5e-3
    """Standard deviation (rad/s, per axis) of the gyroscope bias at the first sample."""
    accel_bias_sigma: float = 5e-2
    """Standard deviation (m/s^2, per axis) of the accelerometer bias at the first sample."""
    noise_seed: int = 0
    """Selects the noise and bias draws, independently of the scene seed: changing it redraws the
    IMU noise of a sequence and leaves its images untouched."""
    start_time_ns: int = 1_600_000_000_000_000_000
    """Timestamp of the first frame and IMU sample (nanoseconds, EuRoC-style epoch time)."""


@dataclasses.dataclass(frozen=True)
class SequenceConfig:
    """One rendered RGB-D + pose sequence."""

    frames: int = 24
    """Frames per sequence."""
    scene: SceneConfig = SceneConfig()
    """Scene generator settings."""
    camera: CameraConfig = CameraConfig()
    """Intrinsics and trajectory settings."""
    photometric: PhotometricConfig = PhotometricConfig()
    """Illumination, noise and blur settings."""
    render: RenderConfig = RenderConfig()
    """Resolution and anti-aliasing."""
    imu: ImuConfig | None = None
    """A simulated IMU (and the C2 spline trajectory it implies); None renders along the camera path
    itself, as every preset made before the IMU existed does (their data stay bit-identical)."""


@dataclasses.dataclass(frozen=True)
class TrackConfig:
    """Ground-truth tracks from depth + pose (works for any RGB-D sequence)."""

    max_corners: int = 150
    """GFTT maximum corner count (VINS-Mono's max_cnt)."""
    quality: float = 0.01
    """GFTT quality level (VINS-Mono)."""
    min_distance: float = 30.0
    """GFTT minimum distance between corners in pixels (VINS-Mono's min_dist)."""
    block_size: int = 3
    """GFTT block size."""
    margin: int = 15
    """Border (pixels) a track must keep so a 31x31 patch centred on it fits in the image."""
    depth_abs_tol: float = 0.01
    """Absolute slack (metres) of the occlusion test."""
    depth_rel_tol: float = 0.02
    """Relative slack of the occlusion test (fraction of the point's depth)."""
    edge_rel_tol: float = 0.05
    """Frame-0 points whose 3x3 depth neighbourhood spans more than this fraction are rejected."""
    min_parallax: float = 0.5
    """Tracks whose largest parallax over visible frames is below this (degrees) are dropped."""
    min_visible: int = 2
    """Tracks visible in fewer frames than this (frame 0 included) are dropped."""


@dataclasses.dataclass(frozen=True)
class DatasetConfig:
    """A dataset: N sequences generated from one base seed (sequence i uses seed (seed, salt, i))."""

    sequence: SequenceConfig = SequenceConfig()
    """How each sequence is rendered."""
    tracks: TrackConfig = TrackConfig()
    """How ground-truth tracks are extracted."""
    sequences: int = 8
    """Number of sequences."""
    seed: int = 0
    """Base seed."""
    seed_salt: int = 0
    """Separates the seed streams of presets, so train and eval never share a sequence seed."""


def _tuples(v: Any) -> Any:
    return tuple(_tuples(x) for x in v) if isinstance(v, list) else v


def config_from_dict(cls: type, d: dict) -> Any:
    """The config ``cls`` (a frozen dataclass of this module) from its JSON form, e.g. a manifest's
    ``config`` (lists become tuples, nested configs are rebuilt, missing fields take defaults)."""
    hints = typing.get_type_hints(cls)
    unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
    if unknown:
        raise ValueError(f"{cls.__name__} has no field(s) {sorted(unknown)}")
    kw = {}
    for name, value in d.items():
        hint = hints[name]
        options = typing.get_args(hint) if isinstance(hint, types.UnionType) else (hint,)
        nested = [t for t in options if dataclasses.is_dataclass(t)]
        kw[name] = config_from_dict(nested[0], value) if nested and isinstance(value, dict) else _tuples(value)
    return cls(**kw)
