"""The methods ``kltnet eval-flow`` compares: their inputs, units and known-flow accuracy."""

import dataclasses
import types
from pathlib import Path

import cv2
import jax.numpy as jnp
import numpy as np
import pytest
import skimage.data

import data_gen
from kltnet_jax import losses
from kltnet_jax.eval import flow as fe
from kltnet_jax.models import CoarseFlowConfig, CoarseFlowNet, init_coarse_flow
from kltnet_jax.ops import to_gray
from kltnet_jax.pretrained import FlowPredictor

GRID = CoarseFlowConfig().downsample


def test_uint8_gray_is_opencvs(rng):
    """The OpenCV methods and GFTT see ``to_gray(.., "uint8")``: bit-identical to cv2's
    RGB2GRAY (which rounds in fixed point, so ``rint(255 * float luma)`` would differ by 1 on
    some colours), and grayscale input passes through."""
    v = np.arange(0, 2**24, 7, dtype=np.uint32)  # every 7th of all 24-bit colours
    img = np.stack([(v >> 16) & 255, (v >> 8) & 255, v & 255], -1).astype(np.uint8).reshape(-1, 1, 3)
    ref = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    np.testing.assert_array_equal(to_gray(img, "uint8"), ref)
    assert np.any(np.rint(255 * to_gray(img)).astype(np.uint8) != ref)
    frames = rng.integers(0, 256, (2, 5, 7, 3), dtype=np.uint8)
    np.testing.assert_array_equal(
        np.asarray(to_gray(jnp.asarray(frames), "uint8"))[1], cv2.cvtColor(frames[1], cv2.COLOR_RGB2GRAY)
    )
    np.testing.assert_array_equal(to_gray(ref[..., 0], "uint8"), ref[..., 0])
    with pytest.raises(ValueError, match="dtype"):
        to_gray(img, "float64")


def test_make_methods_output_grids():
    """kltnet answers on the model's 1/downsample grid (from its config) and is fed float
    grayscale; OpenCV answers at full resolution."""
    seen = []

    def pair_flow(g0, g1):
        seen.append((g0, g1))
        return np.zeros((g0.shape[0] // 2, g0.shape[1] // 2, 2), np.float32)

    model = types.SimpleNamespace(config=dataclasses.replace(CoarseFlowConfig(), downsample=2))
    predictor = types.SimpleNamespace(model=model, pair_flow=pair_flow)
    f0 = cv2.resize(skimage.data.astronaut(), (64, 48), interpolation=cv2.INTER_AREA)
    f1 = np.roll(f0, 1, axis=1)
    methods = fe.make_methods(fe.FlowEvalConfig(data=Path("unused")), predictor)
    flow, scale = methods["kltnet"](f0, f1)
    assert scale == 2 and flow.shape == (24, 32, 2)
    np.testing.assert_array_equal(seen[0][0], to_gray(f0))
    np.testing.assert_array_equal(seen[0][1], to_gray(f1))
    for name in ("dis", "farneback"):
        flow, scale = methods[name](f0, f1)
        assert scale == 1 and flow.shape == (48, 64, 2) and flow.dtype == np.float32


def _translated_pair(shift, size=(120, 160), origin=(60.0, 40.0)):
    """frame1(p) = frame0(p - shift): content moves by ``shift``, so GT flow is ``shift`` everywhere.

    cv2.warpAffine with a forward matrix puts source pixel q at q + t, with t = shift - origin for
    frame 1 and -origin for frame 0; cubic interpolation realises the subpixel part.
    """
    base = cv2.resize(skimage.data.camera(), (320, 240), interpolation=cv2.INTER_AREA)
    H, W = size
    ox, oy = origin
    f0 = cv2.warpAffine(base, np.float64([[1, 0, -ox], [0, 1, -oy]]), (W, H), flags=cv2.INTER_CUBIC)
    f1 = cv2.warpAffine(base, np.float64([[1, 0, shift[0] - ox], [0, 1, shift[1] - oy]]), (W, H), flags=cv2.INTER_CUBIC)
    gt = np.broadcast_to(np.float32(shift), (H, W, 2)).copy()
    valid = np.ones((H, W), bool)
    return data_gen.FlowPair(f0, f1, gt, valid)


def test_dis_on_pure_translation_has_subpixel_epe():
    shift = (2.3, -1.6)
    pair = _translated_pair(shift)
    dis = {"dis": lambda a, b: (fe.dis_flow(a, b), 1)}
    corners = fe.CornerConfig(min_distance=10.0)
    r = fe.evaluate_pairs(dis, [pair], corners, grid=GRID)["methods"]["dis"]
    assert r["epe_all"] < 0.5 and r["epe_corners"] < 0.5 and r["epe_quarter"] < 0.5
    # The same scoring of a wrong GT (motion reversed: |2 * shift| = 5.6 px apart) must fail.
    wrong = dataclasses.replace(pair, flow=-pair.flow)
    r_wrong = fe.evaluate_pairs(dis, [wrong], corners, grid=GRID)["methods"]["dis"]
    assert r_wrong["epe_all"] > 4.0
    # Cross-check the numpy EPE with the training loss module's jnp implementation.
    flow = fe.dis_flow(pair.frame0, pair.frame1)
    mask = np.zeros_like(pair.valid)
    mask[10:-10, 10:-10] = True
    ours = fe.endpoint_errors(flow, pair.flow, mask).mean()
    assert ours == pytest.approx(
        float(losses.epe(jnp.asarray(flow), jnp.asarray(pair.flow), jnp.asarray(mask))), rel=1e-5
    )


def test_motorcycle_gt_sign_convention():
    """Left -> right flow is (-disparity, 0): DIS agrees with it and not with (+disparity, 0)."""
    p = data_gen.motorcycle_pair()
    assert p.frame0.shape == (496, 736, 3) and 0.85 < p.valid.mean() < 0.99
    assert np.all(p.flow[p.valid, 0] < 0) and np.all(p.flow[..., 1] == 0)
    flow = fe.dis_flow(to_gray(p.frame0, "uint8"), to_gray(p.frame1, "uint8"))
    e_chosen = fe.endpoint_errors(flow, p.flow, p.valid)
    flipped = p.flow * np.float32([-1, 1])
    e_opposite = fe.endpoint_errors(flow, flipped, p.valid)
    assert np.median(e_chosen) < 1.0 and e_chosen.mean() < 5.0
    assert e_opposite.mean() > 10 * e_chosen.mean()


def test_iterations_override_reruns_the_shared_update(key):
    """``with_iterations(n)`` must equal a model built with ``iterations=n`` on the same params
    (the update's parameters are shared across iterations), and differ from the trained count."""
    cfg = CoarseFlowConfig(iterations=2)
    model, params = init_coarse_flow(key, cfg, (64, 64))
    rng = np.random.default_rng(0)
    a = rng.random((64, 80), np.float32)
    b = np.roll(a, 2, axis=1)
    base = FlowPredictor(model, params)
    six = base.with_iterations(6)
    direct = FlowPredictor(CoarseFlowNet(dataclasses.replace(cfg, iterations=6)), params)
    np.testing.assert_array_equal(np.asarray(six.pair_flow(a, b)), np.asarray(direct.pair_flow(a, b)))
    assert six.model.config.iterations == 6 and base.model.config.iterations == 2
    assert not np.allclose(np.asarray(six.pair_flow(a, b)), np.asarray(base.pair_flow(a, b)))
    with pytest.raises(ValueError, match="iterations"):
        base.with_iterations(0)
