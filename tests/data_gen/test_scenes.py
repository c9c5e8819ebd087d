"""Scene generation: held-out textures, presets and the low-texture variant."""

from __future__ import annotations

import dataclasses

import numpy as np
from dg_helpers import H, W

from data_gen.gt import compute_tracks
from data_gen.presets import PRESETS, preset
from data_gen.sequence import generate_sequence
from data_gen.textures import EVAL_PHOTOS, TRAIN_PHOTOS


def test_train_and_eval_textures_are_disjoint():
    assert not set(TRAIN_PHOTOS) & set(EVAL_PHOTOS)
    assert PRESETS["eval"].sequence.scene.texture_split == "eval"
    assert PRESETS["lowtex"].sequence.scene.texture_split == "eval"
    assert PRESETS["train"].sequence.scene.texture_split == "train"
    assert len({p.seed_salt for p in PRESETS.values()}) == len(PRESETS)


def test_low_texture_has_less_texture_than_default():
    """Mean gradient energy of low-texture corridors is well below textured scenes (same seeds)."""

    def grad_energy(name: str) -> float:
        cfg = dataclasses.replace(
            preset(name, frames=2, width=W, height=H).sequence,
            photometric=dataclasses.replace(PRESETS[name].sequence.photometric, enabled=False),
        )
        e = []
        for seed in range(3):
            g = generate_sequence(cfg, seed).frames[0].astype(np.float32).mean(-1)
            e.append(np.mean(np.abs(np.diff(g, axis=1))))
        return float(np.median(e))

    assert grad_energy("lowtex") < 0.5 * grad_energy("eval")


def test_generated_sequence_is_sane():
    cfg = preset("train", frames=6, width=W, height=H)
    seq = generate_sequence(cfg.sequence, 3)
    assert seq.frames.shape == (6, H, W, 3) and seq.frames.dtype == np.uint8
    assert (seq.depth > 0).all()  # closed rooms: every ray hits a surface
    assert np.allclose(seq.T_world_cam[:, 3], [0, 0, 0, 1])
    R = seq.T_world_cam[:, :3, :3]
    assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-9)
    tr = compute_tracks(seq, dataclasses.replace(cfg.tracks, min_distance=8.0, min_parallax=0.0))
    assert tr.tracks.shape[1] > 5 and tr.visible[0].all()


def test_motion_blur_and_photometry_change_colour_not_geometry():
    """Blur and illumination alter frames only; depth and poses (the GT) stay those of the frame time."""
    base = preset("train", frames=4, width=W, height=H).sequence
    clean = dataclasses.replace(base, photometric=dataclasses.replace(base.photometric, enabled=False))
    blurred = dataclasses.replace(base, photometric=dataclasses.replace(base.photometric, motion_blur_prob=1.0))
    a, b = generate_sequence(clean, 11), generate_sequence(blurred, 11)
    np.testing.assert_array_equal(a.depth, b.depth)
    np.testing.assert_array_equal(a.T_world_cam, b.T_world_cam)
    assert np.abs(a.frames.astype(int) - b.frames.astype(int)).mean() > 1.0


def test_exposure_times_shrink_is_centred_and_clip_reproduces_the_old_rule():
    from data_gen.sequence import exposure_times

    for j in range(6):
        t = exposure_times(j, 6, 0.8, 3, "shrink")
        assert np.isclose(t.mean(), j) and t.min() >= 0 and t.max() <= 5
    old = [np.clip(j + 0.8 * (np.arange(3) / 2 - 0.5), 0, 5) for j in range(6)]
    np.testing.assert_array_equal([exposure_times(j, 6, 0.8, 3, "clip") for j in range(6)], old)
    assert not np.isclose(exposure_times(0, 6, 0.8, 3, "clip").mean(), 0)
    np.testing.assert_array_equal(exposure_times(2, 6, 0.8, 3, "shrink"), exposure_times(2, 6, 0.8, 3, "clip"))


def test_blurred_end_frames_are_centred_on_their_gt_pose_with_shrink():
    """Blur with no other photometric change, against the clean render of the same seed (same
    scene, path and GT): with ``clip`` frame 0 averages only later sub-exposures, so it is
    displaced from the clean frame (phase correlation, px); with ``shrink`` it is not."""
    import cv2

    base = preset("train", frames=4, width=320, height=240).sequence
    ph = dataclasses.replace(
        base.photometric,
        gain=(1.0, 1.0),
        gain_step=0.0,
        gamma=(1.0, 1.0),
        gamma_step=0.0,
        noise_sigma=(0.0, 0.0),
        motion_blur_prob=1.0,
        exposure=(0.8, 0.8),
    )
    clean = generate_sequence(dataclasses.replace(base, photometric=dataclasses.replace(ph, enabled=False)), 5)
    shift = {}
    for ends in ("clip", "shrink"):
        seq = generate_sequence(dataclasses.replace(base, photometric=dataclasses.replace(ph, blur_ends=ends)), 5)
        np.testing.assert_array_equal(seq.T_world_cam, clean.T_world_cam)
        g = [cv2.cvtColor(f, cv2.COLOR_RGB2GRAY).astype(np.float64) for f in (clean.frames[0], seq.frames[0])]
        (dx, dy), _ = cv2.phaseCorrelate(g[0], g[1])
        shift[ends] = float(np.hypot(dx, dy))
    assert shift["shrink"] < 0.05
    assert shift["clip"] > 0.2
