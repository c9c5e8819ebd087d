"""lk_align: exact zero on aligned patches, sub-pixel shifts of an analytic image recovered, OpenCV
LK as an outside oracle on a photograph, texture test, photometric invariance, gradients."""

from __future__ import annotations

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import skimage.data

from kltnet_jax.ops import extract_patches, lk_align, lk_align_batch

R = 31


def analytic_patch(centre, r=R):
    """A smooth blob pattern evaluated exactly (no interpolation) on the patch grid around
    ``centre`` (x, y): ``f(x, y) = 0.5 + 0.25 sin(0.45 x + 0.2 y) cos(0.35 y - 0.1 x)``."""
    h = (r - 1) // 2
    d = np.arange(-h, h + 1, dtype=np.float64)
    y, x = np.meshgrid(d + centre[1], d + centre[0], indexing="ij")
    return 0.5 + 0.25 * np.sin(0.45 * x + 0.2 * y) * np.cos(0.35 * y - 0.1 * x)


def test_identical_patches_give_exactly_zero_from_any_start(rng):
    """Template == patch: the residual vanishes at offset 0, so Gauss-Newton lands there."""
    t = jnp.asarray(analytic_patch((3.0, -2.0)), jnp.float32)
    for start in rng.uniform(-1.0, 1.0, (5, 2)):
        res = lk_align(t, t, jnp.asarray(start, jnp.float32), iterations=8)
        assert bool(res.accepted)
        np.testing.assert_allclose(np.asarray(res.offset), 0.0, atol=1e-4)


@pytest.mark.parametrize("shift", [(0.3, -0.2), (-1.4, 0.9), (2.5, 1.7)])
def test_recovers_subpixel_shift_of_an_analytic_image(x64, shift):
    """The current patch is the analytic image around p + s, the template around p: the true
    offset is exactly -s.  The only error left is bilinear resampling of a smooth function
    (O(h^2 f'') ~ 1e-3 px here)."""
    p = np.array([1.0, 2.0])
    t = jnp.asarray(analytic_patch(p))
    x = jnp.asarray(analytic_patch(p + np.asarray(shift)))
    res = lk_align(t, x, jnp.zeros(2), iterations=10)
    np.testing.assert_allclose(np.asarray(res.offset), -np.asarray(shift), atol=0.01)
    # One iteration is not enough for a 2-3 px shift: the iterations matter.
    if max(abs(s) for s in shift) > 2:
        one = lk_align(t, x, jnp.zeros(2), iterations=1)
        assert np.max(np.abs(np.asarray(one.offset) + np.asarray(shift))) > 0.05


def test_agrees_with_opencv_lk_on_a_photograph(rng):
    """OpenCV's single-level LK (21x21 window) and lk_align (21x21 window) on the same frames
    with a true 2-D sub-pixel translation; both land within a few hundredths of a pixel of the
    truth, and of each other."""
    img = skimage.data.camera()
    s = np.array([0.6, -0.35])
    M = np.float32([[1, 0, -s[0]], [0, 1, -s[1]]])  # frame1(x) = frame0(x + s): points move by -s
    img1 = cv2.warpAffine(
        img.astype(np.float32), M, img.shape[::-1], flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT
    )
    pts = cv2.goodFeaturesToTrack(img, 60, 0.01, 15, mask=_margin_mask(img.shape, 40)).reshape(-1, 2)
    ours, _ = _align_all(img.astype(np.float32) / 255, img1 / 255, pts)
    cv, st, _ = cv2.calcOpticalFlowPyrLK(
        img,
        np.clip(np.rint(img1), 0, 255).astype(np.uint8),
        pts.reshape(-1, 1, 2),
        None,
        winSize=(21, 21),
        maxLevel=0,
        criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.001),
    )
    truth = pts - s
    ok = st.reshape(-1).astype(bool)
    e_ours = np.linalg.norm(ours - truth, axis=1)
    e_cv = np.linalg.norm(cv.reshape(-1, 2)[ok] - truth[ok], axis=1)
    assert np.median(e_cv) < 0.05
    assert np.median(e_ours) < 0.05
    assert np.median(np.linalg.norm(ours[ok] - cv.reshape(-1, 2)[ok], axis=1)) < 0.05


def _margin_mask(shape, m):
    mask = np.zeros(shape, np.uint8)
    mask[m:-m, m:-m] = 255
    return mask


def _align_all(img0, img1, pts, **kw):
    p = jnp.asarray(pts, jnp.float32)
    t, _ = extract_patches(jnp.asarray(img0, jnp.float32), p, R)
    x, _ = extract_patches(jnp.asarray(img1, jnp.float32), p, R)  # coarse position = p (no motion)
    res = jax.vmap(lambda a, b: lk_align(a, b, jnp.zeros(2), iterations=10, **kw))(t, x)
    return np.asarray(p + res.offset), res


def test_joint_templates_meet_between_their_optima(x64):
    """Two templates cut 0.6 px left and right of where the current patch is centred: alone each
    pulls the offset to its own place (-+0.6); jointly (equal texture, symmetric) to ~0."""
    x = jnp.asarray(analytic_patch((0.0, 0.0)))
    left = jnp.asarray(analytic_patch((-0.6, 0.0)))
    right = jnp.asarray(analytic_patch((0.6, 0.0)))
    for t, want in ((left, -0.6), (right, 0.6)):
        np.testing.assert_allclose(
            np.asarray(lk_align(t, x, jnp.zeros(2), iterations=10).offset), [want, 0.0], atol=0.01
        )
    joint = lk_align(jnp.stack([left, right]), x, jnp.asarray([0.3, 0.1]), iterations=10)
    assert abs(float(joint.offset[0])) < 0.1 and abs(float(joint.offset[1])) < 0.01


def test_flat_patch_keeps_the_start():
    """No texture: the Hessian is ~0, the texture test fails and the start offset comes back."""
    flat = jnp.full((R, R), 0.4, jnp.float32)
    start = jnp.asarray([0.7, -0.3], jnp.float32)
    res = lk_align(flat, flat + 1e-4, start)
    assert not bool(res.accepted)
    np.testing.assert_array_equal(np.asarray(res.offset), np.asarray(start))


def test_gain_and_bias_invariance():
    """The current frame is 1.6x brighter plus 0.1: with gain normalisation the shift is found as
    if nothing changed."""
    p = np.array([0.0, 0.0])
    s = np.array([0.8, -0.6])
    t = jnp.asarray(analytic_patch(p), jnp.float32)
    x = jnp.asarray(1.6 * analytic_patch(p + s) + 0.1, jnp.float32)
    with_gain = lk_align(t, x, jnp.zeros(2), iterations=10)
    np.testing.assert_allclose(np.asarray(with_gain.offset), -s, atol=0.01)
    assert bool(with_gain.accepted)


def test_start_outside_the_patch_is_refused():
    t = jnp.asarray(analytic_patch((0.0, 0.0)), jnp.float32)
    res = lk_align(t, t, jnp.asarray([6.0, 0.0], jnp.float32), window=21)  # limit (31 - 21) / 2 = 5
    assert not bool(res.accepted)
    np.testing.assert_array_equal(np.asarray(res.offset), [6.0, 0.0])


def test_gradients_are_finite_and_reach_the_patch():
    t = jnp.asarray(analytic_patch((0.0, 0.0)), jnp.float32)
    x = jnp.asarray(analytic_patch((0.4, 0.2)), jnp.float32)

    def f(x, o):
        return jnp.sum(lk_align(t, x, o, iterations=3).offset)

    gx, go = jax.grad(f, argnums=(0, 1))(x, jnp.zeros(2, jnp.float32))
    assert np.all(np.isfinite(np.asarray(gx))) and np.all(np.isfinite(np.asarray(go)))
    assert float(jnp.abs(gx).sum()) > 0


@pytest.mark.parametrize("window", [20, 1, 31])
def test_bad_window_is_refused(window):
    t = jnp.zeros((R, R), jnp.float32)
    with pytest.raises(ValueError, match="window"):
        lk_align(t, t, jnp.zeros(2), window=window)


def test_shifted_window_is_bilinear_sampling(rng):
    """The block-slice sampler of the LK loop equals ``bilinear_sample`` on the shifted grid,
    including offsets at the edges of its range (where the upper tap takes weight 1)."""
    from kltnet_jax.ops import bilinear_sample, shifted_window
    from kltnet_jax.ops._patches import patch_offsets

    r, w = 31, 21
    lo = (r - w) // 2
    patches = jnp.asarray(rng.uniform(size=(9, r, r)).astype(np.float32))
    offsets = jnp.asarray(
        np.concatenate(
            [
                rng.uniform(-lo, lo, size=(5, 2)),
                [[lo, lo], [-lo, -lo], [lo, -lo], [0.0, 0.0]],
            ]
        ).astype(np.float32)
    )
    got = shifted_window(patches, offsets, w)
    grid = patch_offsets(w) + (r - 1) // 2
    want = jnp.stack([bilinear_sample(p, grid + o[None, None], mode="edge")[0] for p, o in zip(patches, offsets)])
    np.testing.assert_allclose(got, want, atol=2e-6)
    np.testing.assert_array_equal(got[-1], patches[-1][lo : lo + w, lo : lo + w])  # zero shift: the window itself


def test_masks_keep_the_alignment_to_real_pixels_at_the_border():
    """A feature 3 px from the left edge of a smooth image shifted by (0.6, -0.3) px: the patches
    cut there read the replicated border over 12 of their 31 columns.  With the real-pixel masks
    the LK recovers the shift to 0.02 px; treating the replicated columns as image pulls it off."""
    from kltnet_jax.ops import extract_patches, patch_mask

    H, W = 64, 80
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)

    def scene(dx, dy):
        x, y = xx - dx, yy - dy
        return (
            0.5
            + 0.2 * np.sin(0.45 * x + 0.2 * y)
            + 0.15 * np.cos(0.3 * y - 0.25 * x)
            + 0.1 * np.sin(0.8 * x * 0.5 + 0.55 * y)
        ).astype(np.float32)

    shift = np.array([0.6, -0.3])
    p = np.array([[3.0, 30.0]], np.float32)
    t_img, c_img = jnp.asarray(scene(0, 0)), jnp.asarray(scene(*shift))
    template, _ = extract_patches(t_img, jnp.asarray(p))
    patch, _ = extract_patches(c_img, jnp.asarray(p))
    tm, pm = patch_mask(jnp.asarray(p), H, W), patch_mask(jnp.asarray(p), H, W)
    masked = lk_align_batch(
        template[:, None], patch, jnp.zeros((1, 2)), template_mask=tm[:, None], patch_mask=pm, iterations=10
    )
    plain = lk_align_batch(template[:, None], patch, jnp.zeros((1, 2)), iterations=10)
    err_masked = np.linalg.norm(np.asarray(masked.offset[0]) - shift)
    err_plain = np.linalg.norm(np.asarray(plain.offset[0]) - shift)
    assert bool(masked.accepted[0]) and err_masked < 0.02, err_masked
    assert err_plain > 3 * err_masked, (err_plain, err_masked)


def test_all_ones_masks_change_nothing(rng):
    """Masks of ones give the unmasked alignment (to float32 rounding: another summation order)."""
    r = 31
    t = jnp.asarray(rng.random((6, 2, r, r)), jnp.float32)
    x = jnp.asarray(rng.random((6, r, r)), jnp.float32)
    o = jnp.asarray(rng.uniform(-1, 1, (6, 2)), jnp.float32)
    a = lk_align_batch(t, x, o)
    b = lk_align_batch(t, x, o, template_mask=jnp.ones_like(t), patch_mask=jnp.ones_like(x))
    for u, v in zip(a, b):
        np.testing.assert_allclose(np.asarray(u, np.float64), np.asarray(v, np.float64), atol=2e-5, rtol=1e-4)
