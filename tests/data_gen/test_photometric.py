"""Without illumination change or noise, intensities along GT tracks stay constant."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
from dg_helpers import CLEAN, TRACKS, K, pose

import data_gen as dg
from data_gen.gt import compute_tracks
from data_gen.scene import single_quad_scene
from data_gen.sequence import render_sequence
from data_gen.textures import photo_texture


def _bilinear(img: np.ndarray, p: np.ndarray) -> np.ndarray:
    x0, y0 = np.floor(p[:, 0]).astype(int), np.floor(p[:, 1]).astype(int)
    fx, fy = p[:, 0] - x0, p[:, 1] - y0
    a, b = img[y0, x0], img[y0, x0 + 1]
    c, d = img[y0 + 1, x0], img[y0 + 1, x0 + 1]
    return (a * (1 - fx) + b * fx) * (1 - fy) + (c * (1 - fx) + d * fx) * fy


def test_intensity_constant_along_tracks():
    """A fronto-parallel plane and a camera translating parallel to it: every frame is the same
    continuous (anti-aliased, mip-filtered) image shifted by a sub-pixel amount, so the rendered
    intensity at a GT track position is the frame-0 intensity.  What remains is rounding to uint8
    (<= 0.5 in each frame) and bilinear interpolation of frame j between pixel centres, bounded by
    ``(|I_xx| + |I_yy|) / 8 + |I_xy| / 4`` with second differences taken around the track.  Shifting
    the tracks by half a pixel must break the bound (the test can fail)."""
    scene = single_quad_scene(
        [-6.0, -6.0, 3.0],
        [12.0, 0.0, 0.0],
        [0.0, 12.0, 0.0],
        photo_texture("astronaut", 256, np.random.default_rng(3)),
        tiles=(1.5, 1.5),
    )
    poses = np.stack([pose([0, 0, 0], [0.037 * j, 0.021 * j, 0.0]) for j in range(10)])
    seq = render_sequence(scene, K, poses, CLEAN, np.random.default_rng(0))
    tr = compute_tracks(seq, TRACKS)
    assert tr.tracks.shape[1] >= 30
    gray = [cv2.cvtColor(f, cv2.COLOR_RGB2GRAY).astype(np.float64) for f in seq.frames]

    g0 = gray[0]
    ixx = np.abs(g0[1:-1, 2:] - 2 * g0[1:-1, 1:-1] + g0[1:-1, :-2])
    iyy = np.abs(g0[2:, 1:-1] - 2 * g0[1:-1, 1:-1] + g0[:-2, 1:-1])
    ixy = np.abs(g0[2:, 2:] - g0[2:, :-2] - g0[:-2, 2:] + g0[:-2, :-2]) / 4
    curv = np.pad(ixx / 8 + iyy / 8 + ixy / 4, 1)
    curv = cv2.dilate(curv.astype(np.float32), np.ones((5, 5), np.uint8))  # local maximum

    p0 = tr.tracks[0].astype(np.float64)
    ref = _bilinear(g0, p0)
    bound = 1.0 + curv[np.rint(p0[:, 1]).astype(int), np.rint(p0[:, 0]).astype(int)] + 0.05
    worst, shifted_fail = -np.inf, 0
    for j in range(1, len(seq)):
        vis = tr.visible[j]
        pj = tr.tracks[j].astype(np.float64)
        err = np.abs(_bilinear(gray[j], pj[vis]) - ref[vis])
        worst = max(worst, float((err / bound[vis]).max()))
        off = np.abs(_bilinear(gray[j], pj[vis] + 0.5) - ref[vis])
        shifted_fail += int((off > bound[vis]).sum())
        assert np.all(err <= bound[vis]), (j, err.max(), bound[vis][err.argmax()])
    print(f"largest error / bound {worst:.3f}; half-pixel shift breaks it {shifted_fail} times")
    assert shifted_fail > 0.2 * tr.visible[1:].sum()


def test_sensor_model_shot_noise_vignetting_and_jpeg():
    """Shot noise: the variance is read^2 + k * I at two grey levels; vignetting: a noiseless flat
    image falls to 1 - v at the corners; JPEG: the frame is OpenCV's round trip at that quality."""
    import cv2

    from data_gen.photometric import apply_photometry, vignetting_gain

    rng = np.random.default_rng(0)
    H, W = 200, 240
    for level in (40.0, 200.0):
        flat = np.full((H, W, 3), level, np.float32)
        out = apply_photometry(flat, 1.0, 1.0, 2.0, rng, shot_noise=0.25).astype(np.float64)
        want = 2.0**2 + 0.25 * level
        assert abs(out.var() / want - 1) < 0.05, (level, out.var(), want)
    flat = np.full((H, W, 3), 200.0, np.float32)
    vig = apply_photometry(flat, 1.0, 1.0, 0.0, rng, vignetting=0.3).astype(np.float64)
    np.testing.assert_allclose(vig[..., 0], np.rint(200.0 * vignetting_gain(H, W, 0.3)), atol=1)
    assert vig[0, 0, 0] == np.rint(200 * 0.7) and vig[H // 2, W // 2, 0] >= 199
    img = (rng.random((H, W, 3)) * 255).astype(np.float32)
    plain = apply_photometry(img, 1.0, 1.0, 0.0, np.random.default_rng(1))
    jpeg = apply_photometry(img, 1.0, 1.0, 0.0, np.random.default_rng(1), jpeg_quality=40)
    ok, buf = cv2.imencode(".jpg", plain[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 40])
    np.testing.assert_array_equal(jpeg, cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1])
    assert np.abs(jpeg.astype(int) - plain).mean() > 1


def test_presets_without_the_sensor_model_keep_their_manifest_and_draws():
    """``sensor=None`` adds nothing to the manifest and draws nothing more, so datasets made
    before the sensor model resume and regenerate bit-identically; ``train_real`` has it."""
    from data_gen.photometric import draw_photometry
    from data_gen.storage import config_dict
    from data_gen.textures import PROBE_PHOTOS, photo_names

    assert "sensor" not in config_dict(dg.preset("train_mix"))["sequence"]["photometric"]
    assert config_dict(dg.preset("train_real"))["sequence"]["photometric"]["sensor"]["jpeg_prob"] == 0.5
    cfg = dg.preset("train_mix").sequence.photometric
    a, b = np.random.default_rng(3), np.random.default_rng(3)
    draw_photometry(cfg, 24, a)
    draw_photometry(dataclasses.replace(cfg, sensor=dg.SensorConfig()), 24, b)
    assert a.random() != b.random()  # the sensor model draws after the others ...
    a, c = np.random.default_rng(3), np.random.default_rng(3)
    pa, pc = draw_photometry(cfg, 24, a), draw_photometry(cfg, 24, c)
    np.testing.assert_array_equal(pa.gain, pc.gain)
    assert a.random() == c.random()  # ... and without it nothing more is drawn
    assert not set(PROBE_PHOTOS) & set(photo_names("train_real"))
    assert not set(photo_names("train_real")) & set(photo_names("eval"))
