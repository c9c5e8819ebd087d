"""Named dataset presets.  Each preset has its own seed salt, so the same ``--seed`` never yields the
same sequence in two presets; the eval presets also use the held-out texture pool."""

from __future__ import annotations

import dataclasses

from .config import CameraConfig, DatasetConfig, PhotometricConfig, RenderConfig, SceneConfig, SequenceConfig

_EVAL_SCENE = SceneConfig(texture_split="eval")
_EVAL_CAMERA = CameraConfig(motions=("smooth", "slow"), speed=(0.005, 0.015), rotation_noise=2.0, look_interval=60)
# Training motion that spans the held-out range (handheld-slow to fast, plus rotation bursts)
# instead of only fast motion: translation 0.5-5 cm/frame ('slow' paths 0.2-1.2 cm).
_MIX_CAMERA = CameraConfig(motions=("smooth", "slow", "rotation_burst"), speed=(0.005, 0.05), slow_speed=(0.002, 0.012))
_LOWTEX = dict(low_texture=True, layouts=("corridor",), n_panels=(0, 1), n_boxes=(0, 1))

PRESETS: dict[str, DatasetConfig] = {
    # Stage-2 training: many short sequences (the paper trains the refiner on 24-frame clips);
    # consecutive pairs of the same sequences train the flow network.
    "train": DatasetConfig(SequenceConfig(frames=24), sequences=1000, seed_salt=1),
    # Stage-2 training mix: the 'train' scenes with _MIX_CAMERA motion and symmetric blur at the
    # sequence ends (the original presets keep their one-sided end frames, so they reproduce).
    "train_mix": DatasetConfig(
        SequenceConfig(frames=24, camera=_MIX_CAMERA, photometric=PhotometricConfig(blur_ends="shrink")),
        sequences=600, seed_salt=7,
    ),
    # Held-out evaluation: long sequences (the paper reports frames 0-40 and 160-200), eval textures.
    # Handheld-like motion (the paper evaluates on Replica): at the training speeds features leave
    # the view within 20-40 frames, and the protocol scores only tracks visible in all frames.
    "eval": DatasetConfig(SequenceConfig(frames=200, scene=_EVAL_SCENE, camera=_EVAL_CAMERA), sequences=20, seed_salt=2),
    # Held-out fast motion: the training motion mix (fast translation, rotation bursts) on eval
    # textures, 40 frames (at these speeds most features leave the view within 20-40 frames).
    "eval_fast": DatasetConfig(SequenceConfig(frames=40, scene=_EVAL_SCENE), sequences=12, seed_salt=6),
    # Low-texture corridors (near-uniform walls, few posters), held out like "eval".
    "lowtex": DatasetConfig(
        SequenceConfig(frames=200, scene=SceneConfig(texture_split="eval", **_LOWTEX)), sequences=10, seed_salt=3,
    ),
    # Low-texture corridors for training (training textures).
    "train_lowtex": DatasetConfig(
        SequenceConfig(frames=24, scene=SceneConfig(**_LOWTEX)), sequences=200, seed_salt=4,
    ),
    # A seconds-long smoke test.
    "debug": DatasetConfig(
        SequenceConfig(frames=8, render=RenderConfig(width=160, height=120),
                       camera=CameraConfig(speed=(0.03, 0.06))),
        sequences=2, seed_salt=5,
    ),
}


def preset(
    name: str, *, sequences: int | None = None, frames: int | None = None, seed: int | None = None,
    width: int | None = None, height: int | None = None,
) -> DatasetConfig:
    """A preset with optional overrides of the most common fields."""
    if name not in PRESETS:
        raise KeyError(f"unknown preset {name!r}; choose from {sorted(PRESETS)}")
    cfg = PRESETS[name]
    seq = cfg.sequence
    if frames is not None:
        seq = dataclasses.replace(seq, frames=frames)
    if width is not None or height is not None:
        seq = dataclasses.replace(seq, render=dataclasses.replace(
            seq.render, width=width or seq.render.width, height=height or seq.render.height))
    return dataclasses.replace(
        cfg, sequence=seq, sequences=cfg.sequences if sequences is None else sequences,
        seed=cfg.seed if seed is None else seed,
    )
