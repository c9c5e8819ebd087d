"""The RGB-D + pose sequence container and the synthetic sequence generator."""

from __future__ import annotations

import dataclasses

import numpy as np
from jaxtyping import Float, UInt8

from . import camera_path as cp
from .config import SequenceConfig
from .photometric import apply_photometry, draw_photometry
from .render import Renderer
from .scene import Scene, build_scene, enclosure
from .trajectory import RigTrajectory, rig_trajectory

Motion = cp.CameraPath | RigTrajectory
"""A continuous trajectory with ``poses(tau) -> T_world_cam`` at frame times (what blur samples)."""


@dataclasses.dataclass(frozen=True)
class Sequence:
    """An RGB-D sequence with poses; what every reader returns and every GT function takes.

    Pixel centres at integer ``(x, y)``; camera x right, y down, z forward (DESIGN.md).
    """

    frames: UInt8[np.ndarray, "T H W 3"]
    """Colour frames, uint8 RGB."""
    depth: Float[np.ndarray, "T H W"]
    """z-depth in metres, float32; 0 or non-finite = invalid."""
    K: Float[np.ndarray, "3 3"]
    """Pinhole intrinsics, float64."""
    T_world_cam: Float[np.ndarray, "T 4 4"]
    """Camera-to-world poses, float64."""

    def __post_init__(self):
        T, H, W = self.depth.shape
        if self.frames.shape[:3] != (T, H, W) or self.T_world_cam.shape != (T, 4, 4) or self.K.shape != (3, 3):
            raise ValueError(
                f"inconsistent sequence: frames {self.frames.shape}, depth {self.depth.shape}, "
                f"K {self.K.shape}, T_world_cam {self.T_world_cam.shape}"
            )

    def __len__(self) -> int:
        return len(self.depth)


def exposure_times(j: int, frames: int, exposure: float, samples: int, ends: str = "clip") -> np.ndarray:
    """Frame times of the ``samples`` sub-exposures averaged into blurred frame ``j`` of ``frames``.

    Centred on ``j`` with spread ``exposure`` (fraction of a frame interval).  ``ends="clip"``
    clamps them into ``[0, frames - 1]`` (one-sided at the ends); ``"shrink"`` narrows the spread
    at the ends instead, so the mean time is always ``j`` (the GT pose's time).
    """
    u = np.arange(samples) / max(samples - 1, 1) - 0.5
    if ends == "clip":
        return np.clip(j + exposure * u, 0, frames - 1)
    if ends == "shrink":
        half = min(0.5 * exposure, j, frames - 1 - j)
        return j + 2.0 * half * u
    raise ValueError(f"blur ends must be 'clip' or 'shrink', got {ends!r}")


def render_sequence(
    scene: Scene,
    K: np.ndarray,
    poses: "Motion | np.ndarray",
    cfg: SequenceConfig,
    rng: np.random.Generator,
) -> Sequence:
    """Render ``scene`` along ``poses`` (a CameraPath or RigTrajectory, or ``(T, 4, 4)`` T_world_cam)
    with photometry; motion blur needs a continuous trajectory."""
    continuous = isinstance(poses, (cp.CameraPath, RigTrajectory))
    T = cfg.frames if continuous else len(poses)
    tau = np.arange(T, dtype=np.float64)
    T_world_cam = poses.poses(tau) if continuous else np.asarray(poses, np.float64)
    photo = draw_photometry(cfg.photometric, T, rng)
    renderer = Renderer(scene, cfg.render)
    H, W = cfg.render.height, cfg.render.width
    frames = np.empty((T, H, W, 3), np.uint8)
    depth = np.empty((T, H, W), np.float32)
    for j in range(T):
        rgb, d = renderer.render_device(K, T_world_cam[j])
        depth[j] = np.asarray(d)
        if photo.blur and continuous and cfg.photometric.blur_samples > 1:
            # Average sub-exposure renders around frame time j; GT stays at the frame's own pose.
            n = cfg.photometric.blur_samples
            times = exposure_times(j, T, photo.exposure, n, cfg.photometric.blur_ends)
            rgb = sum(renderer.render_device(K, pose)[0] for pose in poses.poses(times)) / n
        frames[j] = apply_photometry(
            rgb,
            photo.gain[j],
            photo.gamma[j],
            photo.noise_sigma,
            rng,
            photo.shot_noise,
            photo.vignetting,
            photo.jpeg_quality,
        )
    return Sequence(frames, depth, K, T_world_cam)


def generate_sequence(cfg: SequenceConfig, seed: "int | np.random.SeedSequence") -> Sequence:
    """A random scene, camera path and photometry rendered into a Sequence; deterministic in ``seed``.

    With ``cfg.imu`` the frames are rendered along the rig's C2 spline (:mod:`data_gen.trajectory`);
    :func:`data_gen.visual_inertial.generate_vi_sequence` adds the IMU samples.
    """
    return generate_sequence_and_motion(cfg, seed)[0]


def _draw_motion(cfg: SequenceConfig, rng: np.random.Generator) -> tuple[Motion, np.ndarray]:
    """The first draws of every sequence: layout, motion kind, enclosure, then the trajectory."""
    layout = cfg.scene.layouts[int(rng.integers(len(cfg.scene.layouts)))]
    motion = cfg.camera.motions[int(rng.integers(len(cfg.camera.motions)))]
    extent = enclosure(cfg.scene, layout, rng)
    m = cfg.camera.wall_margin
    path = cp.random_path(cfg.camera, cfg.frames, motion, np.full(3, m), extent - m, rng)
    # The spline draws no random numbers, so every other draw (scene, K, photometry) is unchanged.
    return (path if cfg.imu is None else rig_trajectory(path, cfg.imu)), extent


def generate_motion(cfg: SequenceConfig, seed: "int | np.random.SeedSequence") -> Motion:
    """The trajectory :func:`generate_sequence_and_motion` renders along, without rendering (the
    scene and images are drawn after it from the same stream)."""
    return _draw_motion(cfg, np.random.default_rng(seed))[0]


def generate_sequence_and_motion(cfg: SequenceConfig, seed: "int | np.random.SeedSequence") -> tuple[Sequence, Motion]:
    """:func:`generate_sequence` and the continuous trajectory it rendered along."""
    rng = np.random.default_rng(seed)
    traj, extent = _draw_motion(cfg, rng)
    dense_positions = traj.poses(np.linspace(0, cfg.frames - 1, 4 * cfg.frames))[:, :3, 3]
    scene = build_scene(cfg.scene, extent, dense_positions, rng)
    K = cp.intrinsics_for(cfg.render.width, cfg.render.height, rng.uniform(*cfg.camera.hfov))
    return render_sequence(scene, K, traj, cfg, rng), traj
