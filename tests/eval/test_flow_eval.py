"""``kltnet eval-flow``: report structure on a tiny dataset, and the EPE code against known flows."""

import dataclasses
import json

import cv2
import jax.numpy as jnp
import numpy as np
import pytest
import skimage.data

import data_gen
from kltnet_jax import cli, losses
from kltnet_jax.eval import flow_eval as fe
from kltnet_jax.models import CoarseFlowConfig, init_coarse_flow, sparse_flow
from kltnet_jax.train import save_params

METHODS = ("kltnet", "dis", "farneback")
EPE_KEYS = ("epe_all", "epe_corners", "epe_corners_median", "epe_quarter", "ms_per_pair")


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("flow_eval_data")
    data_gen.write_dataset(root, data_gen.preset("debug", sequences=2, frames=4), "debug")
    return root


def test_cli_report_has_every_method_and_both_epe_kinds(tiny_dataset, tmp_path, key):
    """Through the command line, with a random CoarseFlowNet exported like trained weights."""
    _, params = init_coarse_flow(key, CoarseFlowConfig(), (64, 64))
    weights = tmp_path / "random.msgpack"
    save_params(weights, params, {"model_config": dataclasses.asdict(CoarseFlowConfig())})
    out = tmp_path / "report" / "flow.json"
    cli.main(["eval-flow", "--data", str(tiny_dataset), "--weights", str(weights), "--max-pairs", "3",
              "--iterations", "3", "--out", str(out)])
    res = json.loads(out.read_text())
    assert res["weights"]["iterations"] == 3 and "3 update iterations" in out.with_suffix(".md").read_text()
    assert out.with_suffix(".md").read_text().count("| synthetic |") == 4  # 3 methods + the block-averaged GT
    assert res["weights"]["source"] == "export"
    assert res["synthetic"]["pairs"] == 3 and res["synthetic"]["size"] == [120, 160]
    assert res["motorcycle"]["size"] == [496, 736]
    for part in ("synthetic", "motorcycle"):
        assert res[part]["corners"] > 0
        for m in METHODS:
            entry = res[part]["methods"][m]
            for k in EPE_KEYS:
                assert entry[k] is not None and np.isfinite(entry[k]) and entry[k] >= 0, (part, m, k)
        floor = res[part]["gt_quarter"]
        assert all(np.isfinite(floor[k]) and floor[k] >= 0 for k in EPE_KEYS if k != "ms_per_pair")
        assert floor["ms_per_pair"] is None
    # The debug camera moves slowly (GT flow ~1 px): classical flow must be accurate there.
    assert res["synthetic"]["max_gt_flow"] < 5
    assert res["synthetic"]["methods"]["dis"]["epe_all"] < 1.0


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
    return f0, f1, gt, valid


def test_dis_on_pure_translation_has_subpixel_epe():
    shift = (2.3, -1.6)
    f0, f1, gt, valid = _translated_pair(shift)
    dis = {"dis": lambda a, b: (fe.dis_flow(a, b), 1)}
    r = fe.evaluate_pairs(dis, [(f0, f1, gt, valid)], fe.CornerConfig(min_distance=10.0))["methods"]["dis"]
    assert r["epe_all"] < 0.5 and r["epe_corners"] < 0.5 and r["epe_quarter"] < 0.5
    # The same scoring of a wrong GT (motion reversed: |2 * shift| = 5.6 px apart) must fail.
    r_wrong = fe.evaluate_pairs(dis, [(f0, f1, -gt, valid)], fe.CornerConfig(min_distance=10.0))["methods"]["dis"]
    assert r_wrong["epe_all"] > 4.0
    # Cross-check the numpy EPE with the training loss module's jnp implementation.
    flow = fe.dis_flow(f0, f1)
    mask = np.zeros_like(valid)
    mask[10:-10, 10:-10] = True
    ours = fe.endpoint_errors(flow, gt, mask).mean()
    assert ours == pytest.approx(float(losses.epe(jnp.asarray(flow), jnp.asarray(gt), jnp.asarray(mask))), rel=1e-5)


def test_upsample_flow_matches_sparse_flow(rng):
    """Dense upsampling used for ``epe_all`` = the model's point sampler at integer pixels."""
    q = rng.normal(size=(30, 40, 2)).astype(np.float32)
    H, W = 117, 158  # smaller than the 120x160 grid: frames padded at the bottom/right
    up = fe.upsample_flow(q, (H, W))
    assert up.shape == (H, W, 2)
    pts = np.stack([rng.integers(0, W, 200), rng.integers(0, H, 200)], -1)
    ref = np.asarray(sparse_flow(jnp.asarray(q), jnp.asarray(pts, jnp.float32)))
    np.testing.assert_allclose(up[pts[:, 1], pts[:, 0]], ref, atol=1e-4)
    np.testing.assert_allclose(fe.upsample_flow(np.full((30, 40, 2), 0.5, np.float32), (H, W)), 2.0, atol=1e-6)


def test_motorcycle_gt_sign_convention():
    """Left -> right flow is (-disparity, 0): DIS agrees with it and not with (+disparity, 0)."""
    left, right, gt, valid = fe.motorcycle_pair()
    assert left.shape == (496, 736, 3) and 0.85 < valid.mean() < 0.99
    assert np.all(gt[valid, 0] < 0) and np.all(gt[..., 1] == 0)
    flow = fe.dis_flow(fe.to_gray_u8(left), fe.to_gray_u8(right))
    e_chosen = fe.endpoint_errors(flow, gt, valid)
    flipped = gt * np.float32([-1, 1])
    e_opposite = fe.endpoint_errors(flow, flipped, valid)
    assert np.median(e_chosen) < 1.0 and e_chosen.mean() < 5.0
    assert e_opposite.mean() > 10 * e_chosen.mean()


def test_quarter_floor_is_exact_for_affine_flow_away_from_the_border():
    """Analytic oracle: the mean of an affine field over a 4x4 block is its value at the block
    centre, and bilinear interpolation reproduces an affine field exactly between the outer
    centres; beyond them the upsampler replicates the edge, so the floor is not zero there."""
    H, W = 64, 96
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
    gt = np.stack([0.5 + 0.03 * xs - 0.02 * ys, -1.0 + 0.01 * xs + 0.04 * ys], -1).astype(np.float32)
    valid = np.ones((H, W), bool)
    q = fe.quarter_floor_flow(gt, valid)
    assert q.shape == (16, 24, 2)
    err = np.linalg.norm(fe.upsample_flow(q, (H, W), 4) - gt, axis=-1)
    assert err[2:-2, 2:-2].max() < 1e-4
    assert err[0].max() > 1e-3 and err[:, -1].max() > 1e-3


def test_quarter_floor_fills_empty_blocks_from_their_neighbours():
    """A constant flow with an invalid 8x8 hole (two whole blocks empty): filling the hole with 0
    would bend the interpolation around it; the nearest-block fill keeps the floor exactly 0."""
    H, W = 32, 48
    gt = np.broadcast_to(np.float32([2.5, -1.25]), (H, W, 2)).copy()
    valid = np.ones((H, W), bool)
    valid[8:16, 16:24] = False
    gt[~valid] = np.nan
    q = fe.quarter_floor_flow(gt, valid)
    np.testing.assert_allclose(q, np.broadcast_to(np.float32([2.5, -1.25]) / 4, q.shape), rtol=1e-6)
    e = fe.endpoint_errors(fe.upsample_flow(q, (H, W), 4), gt, valid)
    assert e.max() < 1e-5
    # Odd sizes: the grid covers the padded frame.
    assert fe.quarter_floor_flow(gt[:30, :45], valid[:30, :45]).shape == (8, 12, 2)


def test_iterations_override_reruns_the_shared_update(key):
    """``with_iterations(n)`` must equal a model built with ``iterations=n`` on the same params
    (the update's parameters are shared across iterations), and differ from the trained count."""
    from kltnet_jax.models import CoarseFlowNet
    from kltnet_jax.pretrained import FlowPredictor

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
