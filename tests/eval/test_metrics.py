"""Metrics against hand-computed cases."""

import numpy as np
import pytest

from kltnet_jax.eval import metrics


def _case():
    # 3 tracks, 6 frames.  Track 2 is occluded in GT at frame 3 -> filtered out.
    T, P = 6, 3
    gt = np.zeros((T, P, 2))
    vis = np.ones((T, P), bool)
    vis[3, 2] = False
    pred = gt.copy()
    # Track 0: error 0.5 px in x from frame 1 on; track 1: error 3 px, lost at frame 4.
    pred[1:, 0, 0] = 0.5
    pred[1:, 1, 1] = 3.0
    valid = np.ones((T, P), bool)
    valid[4, 1] = False
    valid[5, 1] = True  # a tracker claiming it back must not resurrect it
    return pred, valid, gt, vis


def test_errors_filter_and_lost_are_inf():
    pred, valid, gt, vis = _case()
    err = metrics.tracking_errors(pred, valid, gt, vis)
    assert err.shape == (5, 2)
    np.testing.assert_allclose(err[:, 0], 0.5)
    np.testing.assert_allclose(err[:3, 1], 3.0)
    assert np.all(np.isinf(err[3:, 1]))


def test_precision_curve_hand_computed():
    pred, valid, gt, vis = _case()
    err = metrics.tracking_errors(pred, valid, gt, vis)
    pc = metrics.precision_curve(err, (0.5, 1.0, 3.0, 3.5, 100.0))
    # 10 observations: 5 at 0.5, 3 at 3.0, 2 lost.  Strictly below the threshold counts.
    np.testing.assert_allclose(pc["precision"], [0.0, 0.5, 0.5, 0.8, 0.8])
    # AP over 1,2,4,8,16: 0.5, 0.5, 0.8, 0.8, 0.8.
    assert metrics.average_precision(err) == pytest.approx(np.mean([0.5, 0.5, 0.8, 0.8, 0.8]))


def test_temporal_errors_intervals():
    err = np.arange(10, dtype=float)[:, None] * np.ones((1, 3))  # frame f has error f
    te = metrics.temporal_errors(err, n_intervals=5)
    np.testing.assert_array_equal(te["start"], [1, 3, 5, 7, 9])
    np.testing.assert_array_equal(te["stop"], [3, 5, 7, 9, 11])
    # interval 0 holds errors {0,0,0,1,1,1}: inverted-cdf median = 0, q75 = 1.
    assert te["median"][0] == 0.0 and te["q75"][0] == 1.0
    assert te["median"][-1] == 8.0
    with pytest.raises(ValueError):
        metrics.temporal_errors(err[:3], n_intervals=5)


def test_survival_and_summary():
    pred, valid, gt, vis = _case()
    s = metrics.survival(valid, vis)
    np.testing.assert_allclose(s, [1, 1, 1, 1, 0.5, 0.5])
    summ = metrics.summarize(pred, valid, gt, vis)
    assert summ["n_tracks"] == 2 and summ["n_obs"] == 10
    assert summ["prec@1px"] == pytest.approx(0.5)
    assert summ["median_first"] == pytest.approx(0.5)  # frame 1: {0.5, 3.0}, lower median


def test_shape_mismatch_raises():
    with pytest.raises(ValueError, match="pred and gt"):
        metrics.tracking_errors(np.zeros((3, 2, 2)), np.ones((3, 2), bool), np.zeros((3, 3, 2)), np.ones((3, 3), bool))
