"""Stage-1 augmentation: geometry stays consistent (crop, flip), colours stay in range."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kltnet_jax.train import (
    AugmentConfig,
    ColorJitterConfig,
    augment_pair,
    hflip,
    photometric,
    random_crop,
    random_hflip,
)


def _translated_pair(rng, H, W, d, C=None):
    """img2 is img1 moved by the integer motion ``d = (dx, dy)``: img2[y + dy, x + dx] = img1[y, x].
    Flow is ``d`` everywhere; valid where the moved pixel lands inside img2."""
    shape = (H + 2 * abs(d[1]), W + 2 * abs(d[0])) + ((C,) if C else ())
    big = rng.uniform(size=shape).astype(np.float32)
    oy, ox = abs(d[1]), abs(d[0])
    img1 = big[oy : oy + H, ox : ox + W]
    img2 = big[oy - d[1] : oy - d[1] + H, ox - d[0] : ox - d[0] + W]
    flow = np.broadcast_to(np.asarray(d, np.float32), (H, W, 2)).copy()
    ys, xs = np.mgrid[:H, :W]
    valid = (xs + d[0] >= 0) & (xs + d[0] < W) & (ys + d[1] >= 0) & (ys + d[1] < H)
    return tuple(jnp.asarray(a) for a in (img1, img2, flow, valid))


def _check_flow_consistent(img1, img2, flow, valid):
    """Every valid pixel whose flow lands inside img2 points at the same colour (integer flows).
    (A crop keeps validity as it was: a target outside the crop is still a correct motion.)"""
    img1, img2, flow, valid = map(np.asarray, (img1, img2, flow, valid))
    ys, xs = np.nonzero(valid)
    x2 = xs + flow[ys, xs, 0].astype(int)
    y2 = ys + flow[ys, xs, 1].astype(int)
    inside = (x2 >= 0) & (x2 < img2.shape[1]) & (y2 >= 0) & (y2 < img2.shape[0])
    ys, xs, y2, x2 = ys[inside], xs[inside], y2[inside], x2[inside]
    assert len(ys) > 0
    np.testing.assert_array_equal(img2[y2, x2], img1[ys, xs])


@pytest.mark.parametrize("C", [None, 3])
def test_crop_keeps_alignment(rng, key, C):
    img1, img2, flow, valid = _translated_pair(rng, 24, 32, (3, -2), C)
    # A position-coded flow map tells which window was cut.
    code = jnp.asarray(np.stack(np.meshgrid(np.arange(32), np.arange(24)), -1), jnp.float32)
    offsets = set()
    for k in jax.random.split(key, 8):
        c1, c2, cf, cv = random_crop(k, img1, img2, code, valid, (16, 20))
        assert c1.shape == (16, 20) + ((C,) if C else ()) and cf.shape == (16, 20, 2) and cv.shape == (16, 20)
        ox, oy = (int(v) for v in np.asarray(cf[0, 0]))
        offsets.add((ox, oy))
        np.testing.assert_array_equal(c1, img1[oy : oy + 16, ox : ox + 20])
        np.testing.assert_array_equal(c2, img2[oy : oy + 16, ox : ox + 20])
        np.testing.assert_array_equal(cv, valid[oy : oy + 16, ox : ox + 20])
        np.testing.assert_array_equal(cf, code[oy : oy + 16, ox : ox + 20])
        _check_flow_consistent(*random_crop(k, img1, img2, flow, valid, (16, 20)))
    assert len(offsets) > 1  # the window does move


def test_crop_with_quarter_resolution_flow(rng, key):
    """Flow at 1/4 resolution: the image window starts at 4x the flow window's corner."""
    img = jnp.asarray(rng.uniform(size=(32, 48)), jnp.float32)
    code = jnp.asarray(np.stack(np.meshgrid(np.arange(12), np.arange(8)), -1), jnp.float32)
    valid = jnp.ones((8, 12), bool)
    for k in jax.random.split(key, 6):
        c1, _, cf, cv = random_crop(k, img, img, code, valid, (16, 24), stride=4)
        assert cf.shape == (4, 6, 2) and cv.shape == (4, 6)
        fx, fy = (int(v) for v in np.asarray(cf[0, 0]))
        np.testing.assert_array_equal(c1, img[4 * fy : 4 * fy + 16, 4 * fx : 4 * fx + 24])
    with pytest.raises(ValueError, match="multiple"):
        random_crop(key, img, img, code, valid, (18, 24), stride=4)
    with pytest.raises(ValueError, match="exceeds"):
        random_crop(key, img, img, code, valid, (36, 24), stride=4)


def test_hflip_negates_flow_x(rng, key):
    img1, img2, flow, valid = _translated_pair(rng, 20, 28, (4, 1))
    f1, f2, ff, fv = hflip(img1, img2, flow, valid)
    np.testing.assert_array_equal(ff[..., 0], -flow[:, ::-1, 0])
    np.testing.assert_array_equal(ff[..., 1], flow[:, ::-1, 1])
    np.testing.assert_array_equal(f1, img1[:, ::-1])
    _check_flow_consistent(f1, f2, ff, fv)
    # Flipped with probability 1, never with probability 0.
    np.testing.assert_array_equal(random_hflip(key, img1, img2, flow, valid, 1.0)[2], ff)
    np.testing.assert_array_equal(random_hflip(key, img1, img2, flow, valid, 0.0)[2], flow)


def test_photometric_range_and_symmetry(rng, key):
    """Strong jitter with noise stays finite and inside [0, 1]; with asymmetric_prob = 0.5 some
    pairs share one draw (identical outputs from identical inputs) and others do not; the same key
    gives the same result. (One compiled function: compiling threefry is the slow part here.)"""
    img = rng.uniform(size=(16, 16, 3)).astype(np.float32)
    img[0, 0] = 0.0
    img[0, 1] = 1.0
    img = jnp.asarray(img)
    strong = ColorJitterConfig(brightness=0.9, contrast=0.9, gamma=0.5, noise_std=0.3, asymmetric_prob=0.5)
    f = jax.jit(jax.vmap(lambda k: photometric(k, img, img, strong)))
    keys = jax.random.split(key, 64)
    outs = f(keys)
    for o in outs:
        assert o.dtype == jnp.float32 and o.shape == (64, 16, 16, 3)
        assert np.all(np.isfinite(o)) and float(o.min()) >= 0.0 and float(o.max()) <= 1.0
        assert not np.any(np.all(np.asarray(o) == np.asarray(img), axis=(1, 2, 3)))  # every image was changed
    same = np.all(np.asarray(outs[0]) == np.asarray(outs[1]), axis=(1, 2, 3))
    assert 10 < same.sum() < 54
    for o, o2 in zip(outs, f(keys)):
        np.testing.assert_array_equal(o, o2)


def test_augment_pair_vmaps_and_is_deterministic(rng, key):
    pairs = [_translated_pair(rng, 24, 32, (2, 1)) for _ in range(4)]
    batch = [np.stack(a) for a in zip(*pairs)]
    cfg = AugmentConfig(crop_size=(16, 24), hflip_prob=0.5, photometric=ColorJitterConfig(asymmetric_prob=0.0))
    f = jax.jit(jax.vmap(lambda k, a, b, fl, v: augment_pair(k, a, b, fl, v, cfg)))
    keys = jax.random.split(key, 4)
    out = f(keys, *batch)
    out_again = f(keys, *batch)
    assert [o.shape for o in out] == [(4, 16, 24), (4, 16, 24), (4, 16, 24, 2), (4, 16, 24)]
    for o, o2 in zip(out, out_again):
        np.testing.assert_array_equal(o, o2)
    # Shared jitter is a monotone map of both images, so the flow still points along the motion:
    # flow x is +2 (unflipped) or -2 (flipped), dy stays 1.
    assert set(np.unique(np.asarray(out[2][..., 0]))) <= {2.0, -2.0}
    np.testing.assert_array_equal(out[2][..., 1], 1.0)
