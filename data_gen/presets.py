"""Named dataset presets.  Each preset has its own seed salt, so the same ``--seed`` never yields the
same sequence in two presets; the eval presets also use the held-out texture pool."""

from __future__ import annotations

import dataclasses

from .config import (
    CameraConfig,
    DatasetConfig,
    ImuConfig,
    PhotometricConfig,
    RenderConfig,
    SceneConfig,
    SensorConfig,
    SequenceConfig,
    TrackConfig,
)

_EVAL_SCENE = SceneConfig(texture_split="eval")
_EVAL_CAMERA = CameraConfig(motions=("smooth", "slow"), speed=(0.005, 0.015), rotation_noise=2.0, look_interval=60)
# Training motion that spans the held-out range (handheld-slow to fast, plus rotation bursts)
# instead of only fast motion: translation 0.5-5 cm/frame ('slow' paths 0.2-1.2 cm).
_MIX_CAMERA = CameraConfig(motions=("smooth", "slow", "rotation_burst"), speed=(0.005, 0.05), slow_speed=(0.002, 0.012))
_LOWTEX = dict(low_texture=True, layouts=("corridor",), n_panels=(0, 1), n_boxes=(0, 1))
# Visual-inertial: handheld walking (0.3-0.8 m/s at 20 Hz, a new viewing direction every 1.5 s),
# slowing into turns (max_accel 0.005 m/frame^2 = 2 m/s^2 at 20 Hz) and never whipping through the
# vertical (max_view_turn_deg); at these limits the IMU sees peaks of about 3 m/s^2 and 1.5 rad/s.
_VIO_CAMERA = CameraConfig(
    motions=("smooth",), speed=(0.015, 0.04), look_interval=30, max_accel=0.005, max_view_turn_deg=60.0
)
# Fast: the training speeds (0.4-1.6 m/s) with rapid-rotation bursts (peaks of 5-7 m/s^2 and 3-5 rad/s).
_VIO_FAST_CAMERA = CameraConfig(motions=("rotation_burst",), max_accel=0.0125, max_view_turn_deg=60.0)
# 20 Hz camera, 200 Hz IMU, 19.95 s per sequence; blur centred on every frame's time, ends included.
_VIO = dict(frames=400, imu=ImuConfig(), photometric=PhotometricConfig(blur_ends="shrink"))

PRESETS: dict[str, DatasetConfig] = {
    # Stage-2 training: many short sequences (the paper trains the refiner on 24-frame clips);
    # consecutive pairs of the same sequences train the flow network.
    "train": DatasetConfig(SequenceConfig(frames=24), sequences=1000, seed_salt=1),
    # Stage-2 training mix: the 'train' scenes with _MIX_CAMERA motion and symmetric blur at the
    # sequence ends (the original presets keep their one-sided end frames, so they reproduce).
    "train_mix": DatasetConfig(
        SequenceConfig(frames=24, camera=_MIX_CAMERA, photometric=PhotometricConfig(blur_ends="shrink")),
        sequences=600,
        seed_salt=7,
    ),
    # Stage-2 training mix closer to real cameras: train_mix's motion, the training photographs
    # without the probes' (texture split train_real) and the sensor model (shot noise,
    # vignetting, auto-exposure steps, JPEG); GT tracks to 1 px of the border, as the tracker keeps them.
    "train_real": DatasetConfig(
        SequenceConfig(
            frames=24,
            camera=_MIX_CAMERA,
            scene=SceneConfig(texture_split="train_real"),
            photometric=PhotometricConfig(blur_ends="shrink", sensor=SensorConfig()),
        ),
        sequences=600,
        seed_salt=11,
        tracks=TrackConfig(margin=1),
    ),
    # Held-out evaluation: long sequences (the paper reports frames 0-40 and 160-200), eval textures.
    # Handheld-like motion (the paper evaluates on Replica): at the training speeds features leave
    # the view within 20-40 frames, and the protocol scores only tracks visible in all frames.
    "eval": DatasetConfig(
        SequenceConfig(frames=200, scene=_EVAL_SCENE, camera=_EVAL_CAMERA), sequences=20, seed_salt=2
    ),
    # Held-out fast motion: the training motion mix (fast translation, rotation bursts) on eval
    # textures, 40 frames (at these speeds most features leave the view within 20-40 frames).
    "eval_fast": DatasetConfig(SequenceConfig(frames=40, scene=_EVAL_SCENE), sequences=12, seed_salt=6),
    # Low-texture corridors (near-uniform walls, few posters), held out like "eval".
    "lowtex": DatasetConfig(
        SequenceConfig(frames=200, scene=SceneConfig(texture_split="eval", **_LOWTEX)),
        sequences=10,
        seed_salt=3,
    ),
    # Low-texture corridors for training (training textures).
    "train_lowtex": DatasetConfig(
        SequenceConfig(frames=24, scene=SceneConfig(**_LOWTEX)),
        sequences=200,
        seed_salt=4,
    ),
    # Visual-inertial evaluation in the EuRoC layout (``--format euroc``): 640x480 at 20 Hz, 200 Hz IMU,
    # ~20 s of handheld motion, held-out textures.
    "vio": DatasetConfig(SequenceConfig(scene=_EVAL_SCENE, camera=_VIO_CAMERA, **_VIO), sequences=5, seed_salt=8),
    # ... with fast motion and rapid-rotation bursts.
    "vio_fast": DatasetConfig(
        SequenceConfig(scene=_EVAL_SCENE, camera=_VIO_FAST_CAMERA, **_VIO),
        sequences=5,
        seed_salt=9,
    ),
    # ... in low-texture corridors.
    "vio_lowtex": DatasetConfig(
        SequenceConfig(scene=SceneConfig(texture_split="eval", **_LOWTEX), camera=_VIO_CAMERA, **_VIO),
        sequences=5,
        seed_salt=10,
    ),
    # A seconds-long smoke test.
    "debug": DatasetConfig(
        SequenceConfig(frames=8, render=RenderConfig(width=160, height=120), camera=CameraConfig(speed=(0.03, 0.06))),
        sequences=2,
        seed_salt=5,
    ),
}


def preset(
    name: str,
    *,
    sequences: int | None = None,
    frames: int | None = None,
    seed: int | None = None,
    width: int | None = None,
    height: int | None = None,
) -> DatasetConfig:
    """A preset with optional overrides of the most common fields."""
    if name not in PRESETS:
        raise KeyError(f"unknown preset {name!r}; choose from {sorted(PRESETS)}")
    cfg = PRESETS[name]
    seq = cfg.sequence
    if frames is not None:
        seq = dataclasses.replace(seq, frames=frames)
    if width is not None or height is not None:
        seq = dataclasses.replace(
            seq,
            render=dataclasses.replace(seq.render, width=width or seq.render.width, height=height or seq.render.height),
        )
    return dataclasses.replace(
        cfg,
        sequence=seq,
        sequences=cfg.sequences if sequences is None else sequences,
        seed=cfg.seed if seed is None else seed,
    )
