"""Patch extraction against OpenCV's ``getRectSubPix`` (the oracle the convention is named after)."""

from __future__ import annotations

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kltnet_jax.ops import bilinear_sample, extract_patches
from kltnet_jax.ops._patches import patch_offsets


def _cv_patches(image: np.ndarray, centres: np.ndarray, size: int) -> np.ndarray:
    return np.stack([cv2.getRectSubPix(image, (size, size), (float(x), float(y))) for x, y in centres])


@pytest.mark.parametrize("method", ["block", "taps", "auto"])
@pytest.mark.parametrize("size", [31, 7])
def test_matches_getrectsubpix_at_subpixel_positions(rng, size, method):
    """Inside the image both are the same bilinear interpolation; outside, both replicate the
    border, so the patches agree everywhere (float32 rounding only)."""
    image = rng.random((60, 80)).astype(np.float32)
    centres = np.stack([rng.uniform(-10, 90, 200), rng.uniform(-10, 70, 200)], -1).astype(np.float32)
    patches, _ = extract_patches(jnp.asarray(image), jnp.asarray(centres), size=size, method=method)
    assert patches.shape == (200, size, size) and patches.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(patches), _cv_patches(image, centres, size), atol=1e-4, rtol=0)


@pytest.mark.parametrize("size", [31, 5])
def test_far_outside_and_nonfinite_centres_match_per_tap_sampling(rng, size):
    """The block form clamps centres that lie beyond the padded border; there every sample of the
    patch is the border row/column, as per-tap edge sampling (the definition) gives. A NaN centre
    gives a NaN patch either way."""
    image = rng.random((40, 30)).astype(np.float32)
    far = np.stack([rng.uniform(-300, 330, 300), rng.uniform(-300, 340, 300)], -1)
    edges = np.array(
        [
            [-size - 0.5, 10.3],
            [29 + size + 0.5, 10.3],
            [12.7, -size - 3.2],
            [12.7, 39 + size + 3.2],
            [-1e6, 1e6],
            [1e6, -1e6],
        ]
    )
    centres = jnp.asarray(np.concatenate([far, edges]), jnp.float32)
    patches, _ = extract_patches(jnp.asarray(image), centres, size=size, method="block")
    points = centres[:, None, None, :] + patch_offsets(size)[None]
    expected, _ = bilinear_sample(jnp.asarray(image), points, mode="edge")
    np.testing.assert_allclose(np.asarray(patches), np.asarray(expected), atol=1e-5, rtol=0)
    for method in ("block", "taps"):
        nan_patch, nan_valid = extract_patches(
            jnp.asarray(image), jnp.asarray([[np.nan, 5.0]], jnp.float32), size=size, method=method
        )
        assert np.all(np.isnan(np.asarray(nan_patch))) and not bool(nan_valid[0])


def test_gradient_in_the_centre_matches_per_tap_sampling(rng):
    """Differentiable in the centre like the per-tap definition (the refiner's training can
    differentiate the cut position)."""
    image = jnp.asarray(rng.random((50, 60)), jnp.float32)
    centres = jnp.asarray(np.stack([rng.uniform(-5, 65, 20), rng.uniform(-5, 55, 20)], -1), jnp.float32)
    w = jnp.asarray(rng.standard_normal((20, 31, 31)), jnp.float32)

    def per_tap(c):
        v, _ = bilinear_sample(image, c[:, None, None, :] + patch_offsets(31)[None], mode="edge")
        return jnp.sum(w * v)

    got = jax.grad(lambda c: jnp.sum(w * extract_patches(image, c, method="block")[0]))(centres)
    np.testing.assert_allclose(np.asarray(got), np.asarray(jax.grad(per_tap)(centres)), atol=1e-3, rtol=1e-4)


def test_auto_cuts_blocks_only_when_the_taps_outnumber_the_padded_image():
    """The tracker's 150 patches in a 640x480 frame are cut as blocks (one padded image), a
    training step's 32 per image as taps (the pad would cost more than the gather)."""

    def pads(P):
        jaxpr = jax.make_jaxpr(lambda i, c: extract_patches(i, c))(jnp.zeros((480, 640)), jnp.zeros((P, 2)))
        return "pad" in str(jaxpr)

    assert pads(150) and not pads(32)


@pytest.mark.parametrize("method", ["block", "taps"])
def test_integer_centre_is_a_plain_crop(rng, method):
    """At an integer centre no interpolation happens: the patch is image[y-15:y+16, x-15:x+16]."""
    image = rng.random((50, 50)).astype(np.float32)
    patches, valid = extract_patches(jnp.asarray(image), jnp.asarray([[20.0, 25.0]], jnp.float32), method=method)
    np.testing.assert_array_equal(np.asarray(patches[0]), image[10:41, 5:36])
    assert bool(valid[0])


def test_validity_at_borders():
    """A 31x31 patch centred at (x, y) is inside a W x H image iff 15 <= x <= W-16 and
    15 <= y <= H-16 (pixel centres at integers); sub-pixel steps across each bound flip it."""
    H, W = 40, 60
    image = jnp.zeros((H, W), jnp.float32)
    eps = 1e-3
    cases = [
        ((15.0, 20.0), True),
        ((15.0 - eps, 20.0), False),
        ((W - 16.0, 20.0), True),
        ((W - 16.0 + eps, 20.0), False),
        ((30.0, 15.0), True),
        ((30.0, 15.0 - eps), False),
        ((30.0, H - 16.0), True),
        ((30.0, H - 16.0 + eps), False),
        ((-100.0, 20.0), False),
        ((30.0, 1e4), False),
        ((float("nan"), 20.0), False),
    ]
    centres = jnp.asarray([c for c, _ in cases], jnp.float32)
    _, valid = extract_patches(image, centres)
    np.testing.assert_array_equal(np.asarray(valid), [v for _, v in cases])


def test_rejects_bad_shapes():
    # TypeError when the suite runs with jaxtyping's runtime checks, ValueError from the body.
    with pytest.raises((ValueError, TypeError), match="image"):
        extract_patches(jnp.zeros((10, 10, 3)), jnp.zeros((1, 2)))
    with pytest.raises((ValueError, TypeError), match="centres"):
        extract_patches(jnp.zeros((10, 10)), jnp.zeros((2,)))
    with pytest.raises(ValueError, match="odd"):
        extract_patches(jnp.zeros((10, 10)), jnp.zeros((1, 2)), size=4)
    with pytest.raises(ValueError, match="method"):
        extract_patches(jnp.zeros((10, 10)), jnp.zeros((1, 2)), method="fast")


def _vins_in_border(p: np.ndarray, H: int, W: int, border: int = 1) -> np.ndarray:
    # VINS-Mono's feature_tracker.cpp inBorder, on cvRound'ed coordinates.
    x, y = np.rint(p[:, 0]).astype(int), np.rint(p[:, 1]).astype(int)
    return (border <= x) & (x < W - border) & (border <= y) & (y < H - border)


def test_in_border_is_vins_monos_rule(rng):
    """Away from exact .5 ties (where cvRound's half-to-even and this rule's half-up differ) the
    rule equals VINS-Mono's inBorder, for NumPy and JAX inputs; NaN is outside."""
    from kltnet_jax.ops import in_border

    H, W = 48, 64
    p = np.stack([rng.uniform(-3, W + 2, 4000), rng.uniform(-3, H + 2, 4000)], -1)
    p = p[np.all(np.abs(p - np.floor(p) - 0.5) > 1e-6, axis=1)]
    want = _vins_in_border(p, H, W)
    assert want.any() and not want.all()
    np.testing.assert_array_equal(in_border(p, H, W), want)
    np.testing.assert_array_equal(np.asarray(in_border(jnp.asarray(p, jnp.float32), H, W)), want)
    assert not in_border(np.array([[np.nan, 10.0]]), H, W)[0]
    # A corner 1 px inside is kept, one at the edge pixel is not.
    np.testing.assert_array_equal(
        in_border(np.array([[1.0, 1.0], [0.0, 5.0], [W - 2.0, H - 2.0], [W - 1.0, 5.0]]), H, W),
        [True, False, True, False],
    )


def test_patch_mask_marks_the_samples_read_from_the_replicated_border(rng):
    """Where the mask is 1 the patch equals getRectSubPix on the image itself; where it is 0 the
    sample lies outside [0, W-1] x [0, H-1], and there getRectSubPix's replicated border and a
    zero-padded image differ (so the mask is what tells them apart)."""
    from kltnet_jax.ops import patch_mask

    H, W, r = 40, 50, 31
    image = rng.random((H, W)).astype(np.float32) + 0.5
    centres = np.array([[3.3, 2.7], [W - 2.6, 20.2], [25.0, 20.0], [1.0, H - 2.0]], np.float32)
    m = np.asarray(patch_mask(jnp.asarray(centres), H, W, r))
    ref = _cv_patches(image, centres, r)
    h = (r - 1) // 2
    padded = np.pad(image, 2 * r)  # zeros outside: differs from the replicated border wherever a sample is out
    zero = _cv_patches(padded, centres + 2 * r, r)
    for k, (cx, cy) in enumerate(centres):
        xs, ys = cx + np.arange(-h, h + 1), cy + np.arange(-h, h + 1)
        want = (ys[:, None] >= 0) & (ys[:, None] <= H - 1) & (xs[None] >= 0) & (xs[None] <= W - 1)
        np.testing.assert_array_equal(m[k] == 1, want)
        np.testing.assert_allclose(ref[k][want], zero[k][want], atol=1e-5)
        assert np.all(np.abs(ref[k][~want] - zero[k][~want]) > 0) or want.all()
    assert m[2].all() and not m[0].all()
