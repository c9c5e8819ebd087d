"""``kltnet_jax.eval.flow`` metric and grid functions against hand-computed values."""

import jax.numpy as jnp
import numpy as np
import pytest

from kltnet_jax.eval import flow as fe
from kltnet_jax.models import CoarseFlowConfig, sparse_flow

GRID = CoarseFlowConfig().downsample


def _field():
    """A 2x3 flow against zero GT: errors |(3, 4)| = 5, |(1, 1)| = sqrt 2, |(-1, 0)| = 1, ..."""
    flow = np.float32([[[3, 4], [0, 2], [6, 8]], [[1, 1], [-1, 0], [0, -3]]])
    valid = np.array([[True, False, True], [True, True, False]])
    return flow, np.zeros_like(flow), valid


def test_endpoint_errors_at_valid_pixels_in_row_major_order():
    flow, gt, valid = _field()
    np.testing.assert_allclose(fe.endpoint_errors(flow, gt, valid), [5.0, 10.0, np.sqrt(2), 1.0])
    # Against a non-zero GT: (3, 4) - (3, 1) = (0, 3).
    gt2 = gt.copy()
    gt2[0, 0] = (3, 1)
    assert fe.endpoint_errors(flow, gt2, valid)[0] == pytest.approx(3.0)
    assert fe.endpoint_errors(flow, gt, np.zeros_like(valid)).shape == (0,)


def test_grid_endpoint_errors_are_in_full_resolution_pixels():
    flow, gt, valid = _field()
    np.testing.assert_allclose(fe.grid_endpoint_errors(flow, gt, valid, 4), [20.0, 40.0, 4 * np.sqrt(2), 4.0])


def test_corner_errors_read_x_as_column_and_skip_invalid_gt():
    flow, gt, valid = _field()
    # (x, y) = (2, 0) is row 0, column 2: (6, 8) -> 10 (row 2 would not exist); (0.9, 1.2)
    # rounds to (1, 1): (-1, 0) -> 1; (1, 0) has invalid GT; (2, 1) as well.
    corners = np.float32([[2, 0], [0.9, 1.2], [1, 0], [2, 1], [0, 1]])
    np.testing.assert_array_equal(fe.corners_with_valid_gt(valid, corners), [True, True, False, False, True])
    np.testing.assert_allclose(fe.corner_errors(flow, gt, valid, corners), [10.0, 1.0, np.sqrt(2)])
    assert fe.corner_errors(flow, gt, valid, np.zeros((0, 2), np.float32)).shape == (0,)


def test_reductions_and_their_empty_cases():
    e = np.array([4.5, 0.5, 2.0, 1.0])
    assert fe.mean_error(e) == pytest.approx(2.0)
    assert fe.median_error(e) == pytest.approx(1.5)
    assert fe.fraction_below(e, 1.0) == pytest.approx(0.25)  # strictly below: 1.0 does not count
    assert fe.fraction_below(e, 1.0 + 1e-9) == pytest.approx(0.5)
    empty = np.zeros(0)
    assert (
        np.isnan(fe.mean_error(empty)) and np.isnan(fe.median_error(empty)) and np.isnan(fe.fraction_below(empty, 1.0))
    )


def test_block_flow_means_and_validity():
    """8x6 flow at scale 2 and 4: block means divided by the scale; a block with one invalid
    pixel is invalid; the partial last block row (6 // 4 = 1) is dropped."""
    ys, xs = np.mgrid[0:6, 0:8].astype(np.float32)
    flow = np.stack([xs, 10 * ys], -1)
    valid = np.ones((6, 8), bool)
    valid[5, 7] = False
    q2, ok2 = fe.block_flow(flow, valid, 2)
    assert q2.shape == (3, 4, 2)
    # Block (row 1, column 2): pixels x in {4, 5}, y in {2, 3}: mean (4.5, 25) / 2.
    np.testing.assert_allclose(q2[1, 2], [2.25, 12.5])
    assert ok2.sum() == 11 and not ok2[2, 3]
    q4, ok4 = fe.block_flow(flow, valid, 4)
    assert q4.shape == (1, 2, 2) and ok4.all()
    np.testing.assert_allclose(q4[0, 1], [5.5 / 4, 15.0 / 4])


def test_upsample_flow_matches_sparse_flow(rng):
    """Dense upsampling used for ``epe_all`` = the model's point sampler at integer pixels."""
    q = rng.normal(size=(30, 40, 2)).astype(np.float32)
    H, W = 117, 158  # smaller than the 120x160 grid: frames padded at the bottom/right
    up = fe.upsample_flow(q, (H, W), GRID)
    assert up.shape == (H, W, 2)
    pts = np.stack([rng.integers(0, W, 200), rng.integers(0, H, 200)], -1)
    ref = np.asarray(sparse_flow(jnp.asarray(q), jnp.asarray(pts, jnp.float32)))
    np.testing.assert_allclose(up[pts[:, 1], pts[:, 0]], ref, atol=1e-4)
    np.testing.assert_allclose(fe.upsample_flow(np.full((30, 40, 2), 0.5, np.float32), (H, W), GRID), 2.0, atol=1e-6)


def test_upsample_flow_at_scale_2_by_hand():
    """Scale 2, one row [0, 1]: full-resolution x = 0..3 sits at (x + 0.5) / 2 - 0.5 =
    -0.25, 0.25, 0.75, 1.25 -> 0 (edge), 0.25, 0.75, 1 (edge), times 2."""
    q = np.zeros((1, 2, 2), np.float32)
    q[0, :, 0] = [0.0, 1.0]
    up = fe.upsample_flow(q, (2, 4), 2)
    np.testing.assert_allclose(up[0, :, 0], [0.0, 0.5, 1.5, 2.0], atol=1e-6)
    np.testing.assert_allclose(up[1], up[0])
    np.testing.assert_array_equal(up[..., 1], 0)


def test_quarter_floor_is_exact_for_affine_flow_away_from_the_border():
    """Analytic oracle: the mean of an affine field over a 4x4 block is its value at the block
    centre, and bilinear interpolation reproduces an affine field exactly between the outer
    centres; beyond them the upsampler replicates the edge, so the floor is not zero there."""
    H, W = 64, 96
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
    gt = np.stack([0.5 + 0.03 * xs - 0.02 * ys, -1.0 + 0.01 * xs + 0.04 * ys], -1).astype(np.float32)
    valid = np.ones((H, W), bool)
    q = fe.quarter_floor_flow(gt, valid, GRID)
    assert q.shape == (16, 24, 2)
    err = np.linalg.norm(fe.upsample_flow(q, (H, W), GRID) - gt, axis=-1)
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
    q = fe.quarter_floor_flow(gt, valid, GRID)
    np.testing.assert_allclose(q, np.broadcast_to(np.float32([2.5, -1.25]) / 4, q.shape), rtol=1e-6)
    e = fe.endpoint_errors(fe.upsample_flow(q, (H, W), GRID), gt, valid)
    assert e.max() < 1e-5
    # Odd sizes: the grid covers the padded frame.
    assert fe.quarter_floor_flow(gt[:30, :45], valid[:30, :45], GRID).shape == (8, 12, 2)
    # Partially valid blocks average only their valid pixels: 3 of 4 valid, values 1, 2, 3 -> 2 / 2.
    f = np.float32([[[1, 0], [2, 0]], [[3, 0], [100, 0]]])
    v = np.array([[True, True], [True, False]])
    np.testing.assert_allclose(fe.quarter_floor_flow(f, v, 2)[0, 0], [1.0, 0.0])
