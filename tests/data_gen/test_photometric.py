"""Without illumination change or noise, intensities along GT tracks stay constant."""

from __future__ import annotations

import cv2
import numpy as np
from data_gen.gt import compute_tracks
from data_gen.scene import single_quad_scene
from data_gen.sequence import render_sequence
from data_gen.textures import photo_texture

from dg_helpers import CLEAN, K, TRACKS, pose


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
    scene = single_quad_scene([-6.0, -6.0, 3.0], [12.0, 0.0, 0.0], [0.0, 12.0, 0.0],
                              photo_texture("astronaut", 256, np.random.default_rng(3)), tiles=(1.5, 1.5))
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
