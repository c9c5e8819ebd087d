"""Precision probes on refiners and trackers whose answers are known by construction."""

from __future__ import annotations

import cv2
import jax.numpy as jnp
import numpy as np
import pytest
import skimage.data

from kltnet_jax.eval import probes
from kltnet_jax.models import RefinerOutput


def _fake(offset_fn):
    """A refiner-shaped function: offset from the inputs, W = I, scale 1."""

    def refine(x0, x_prev, x_cur, f_coarse, f_prev):
        off = offset_fn(x0, x_prev, x_cur, f_coarse, f_prev)
        B = off.shape[0]
        return RefinerOutput(off, jnp.zeros((B, 3)), jnp.broadcast_to(jnp.eye(2), (B, 2, 2)), jnp.ones((B,)))

    return refine


def _image_and_points(n=20):
    img = skimage.data.camera()
    mask = np.zeros(img.shape, np.uint8)
    mask[80:-80, 80:-80] = 255
    pts = cv2.goodFeaturesToTrack(img, n, 0.01, 20, mask=mask).reshape(-1, 2).astype(np.float32)
    return img.astype(np.float32) / 255, pts


def test_identical_triplets_reports_a_constant_offset():
    """A refiner that always answers (0.3, -0.4): magnitude 0.5, bias (0.3, -0.4), no scatter."""
    _, pts = _image_and_points()
    refine = _fake(lambda x0, *_: jnp.broadcast_to(jnp.asarray([0.3, -0.4]), (x0.shape[0], 2)))
    out = probes.identical_triplets(refine, np.zeros((7, 31, 31), np.float32))
    assert out["median"] == pytest.approx(0.5, abs=1e-6)
    assert out["mean_x"] == pytest.approx(0.3, abs=1e-6) and out["mean_y"] == pytest.approx(-0.4, abs=1e-6)
    assert out["std_x"] == pytest.approx(0.0, abs=1e-6) and out["n"] == 7


@pytest.mark.parametrize("fraction", [1.0, 0.5])
def test_shift_response_gain_of_a_known_refiner(fraction):
    """The injected shift arrives as f_coarse; a refiner returning -fraction * f_coarse undoes
    that fraction of it: gain = fraction, residual = (1 - fraction) |s|, nothing across."""
    img, pts = _image_and_points()
    refine = _fake(lambda x0, xp, xc, fc, fp: -fraction * fc)
    out = probes.shift_response(refine, img, pts, (-2.0, 0.5, 1.0))
    for a in ("x", "y"):
        for s in (-2.0, 0.5, 1.0):
            assert out[f"{a}@{s:g}/gain"] == pytest.approx(fraction, abs=1e-5)
            assert out[f"{a}@{s:g}/residual"] == pytest.approx((1 - fraction) * abs(s), abs=1e-5)
            assert out[f"{a}@{s:g}/cross"] == pytest.approx(0.0, abs=1e-6)


def test_one_step_from_gt_zero_refiner_equals_coarse():
    """A pure translation by (1.5, -0.75) px per frame with a coarse flow that reports it exactly
    (in 1/4-resolution pixels): the coarse error is 0, a zero refiner keeps it, and OpenCV LK
    one step from GT is close to 0 too."""
    img = skimage.data.camera().astype(np.float32)
    d = np.array([1.5, -0.75])
    T = 3
    frames = np.stack(
        [
            cv2.warpAffine(
                img,
                np.float32([[1, 0, j * d[0]], [0, 1, j * d[1]]]),
                (512, 512),
                flags=cv2.INTER_CUBIC,
                borderMode=cv2.BORDER_REFLECT,
            )
            for j in range(T)
        ]
    )
    u8 = np.clip(np.rint(frames), 0, 255).astype(np.uint8)
    grays = u8.astype(np.float32) / 255
    _, pts = _image_and_points(15)
    gt = np.stack([pts + j * d for j in range(T)]).astype(np.float32)
    vis = np.ones(gt.shape[:2], bool)
    flows = np.broadcast_to((d / 4).astype(np.float32), (T - 1, 128, 128, 2)).copy()
    zero = _fake(lambda x0, *_: jnp.zeros((x0.shape[0], 2)))
    out = probes.one_step_from_gt(zero, grays, u8, flows, gt, vis)
    assert out["coarse"] == pytest.approx(0.0, abs=1e-4)
    assert out["refined"] == pytest.approx(out["coarse"], abs=1e-6)
    assert out["klt"] < 0.1
    assert out["n"] == 2 * len(pts)


def test_shifted_pair_is_an_exact_shift():
    """At an integer shift the second frame is the first cropped (identical area means); at a
    quarter-pixel shift it is a different sampling of the same image."""
    hi = skimage.data.camera()
    f = probes.shifted_pair(hi, (2.0, 1.0), factor=4, size=(96, 96))
    np.testing.assert_array_equal(f[1][:-1, :-2], f[0][1:, 2:])
    g = probes.shifted_pair(hi, (0.25, 0.0), factor=4, size=(96, 96))
    assert not np.array_equal(g[0], g[1])
    with pytest.raises(ValueError, match="integers"):
        probes.shifted_pair(hi, (0.1, 0.0), factor=4, size=(96, 96))


def test_shifted_image_oracle_tracker_has_zero_error():
    """A tracker that knows the shift is exact; OpenCV KLT is near-exact at integer shifts."""
    photo = skimage.data.camera()
    state = {}

    def oracle(frames, pts):
        return pts - np.asarray(state["d"], np.float32)

    shifts = (0.0, 1.0, 2.5)
    out = {}
    for s in shifts:
        state["d"] = (s, 0.5 * s)
        out.update({k: v for k, v in probes.shifted_image(oracle, photo, (s,)).items() if "@" in k})
    for s in shifts:
        assert out[f"kltnet@{s:g}"] == pytest.approx(0.0, abs=1e-5)
    assert out["klt@0"] < 1e-3 and out["klt@1"] < 0.05
