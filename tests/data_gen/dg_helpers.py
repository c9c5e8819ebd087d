"""Small scenes and cameras shared by the data_gen tests (160x120, clean photometry)."""

from __future__ import annotations

import dataclasses

import numpy as np

from data_gen.config import PhotometricConfig, RenderConfig, SequenceConfig, TrackConfig
from data_gen.textures import procedural_texture
from kltnet_jax.geometry import intrinsics, make_pose, rotation_from_axis_angle

W, H = 160, 120
K = intrinsics(100.0, 100.0, (W - 1) / 2, (H - 1) / 2)
CLEAN = SequenceConfig(
    frames=1,
    render=RenderConfig(width=W, height=H, supersample=2),
    photometric=PhotometricConfig(enabled=False),
)
TRACKS = TrackConfig(min_distance=5.0, max_corners=200, min_parallax=0.0, min_visible=1)


def texture(kind: str = "noise", seed: int = 0, size: int = 256) -> np.ndarray:
    return procedural_texture(kind, size, np.random.default_rng(seed))


def pose(rotvec, centre) -> np.ndarray:
    """``T_world_cam`` with rotation ``exp(rotvec)`` and camera centre ``centre``."""
    return make_pose(rotation_from_axis_angle(np.asarray(rotvec, float)), np.asarray(centre, float))


def with_frames(cfg: SequenceConfig, n: int) -> SequenceConfig:
    return dataclasses.replace(cfg, frames=n)
