"""Tracker arrays -> per-frame observations, and the batched landmark triangulation."""

from __future__ import annotations

import numpy as np
import pytest

from kltnet_jax.vio import observations_from_tracks, pixel_information, segment_track_ids
from kltnet_jax.vio._landmarks import normalised_information, triangulate_tracks


def test_weights_become_pixel_information():
    """W_px = W / sigma_px^2; no weights (KLT) means W = I."""
    W = np.array([[[[2.0, 0.5], [0.5, 1.0]]]])
    np.testing.assert_allclose(pixel_information(W, (1, 1), sigma_px=2.0), W / 4.0)
    np.testing.assert_allclose(pixel_information(None, (3, 2), sigma_px=1.5)[2, 1], np.eye(2) / 2.25)
    with pytest.raises(ValueError, match="sigma_px"):
        pixel_information(None, (1,), sigma_px=0.0)


def test_segment_ids_split_revived_slots():
    valid = np.array([[1, 1], [1, 0], [0, 1], [1, 1]], bool)
    ids = segment_track_ids(valid)
    # Slot 0: frames 0-1, then again at frame 3 (a new track); slot 1: frame 0, then frames 2-3.
    np.testing.assert_array_equal(ids, [[0, 1], [0, -1], [-1, 2], [3, 2]])


def test_observations_from_tracks(rng):
    T, P = 4, 5
    tracks = rng.uniform(0, 100, (T, P, 2))
    valid = np.ones((T, P), bool)
    valid[2, 1] = False
    tracks[3, 4] = np.nan  # a tracker's garbage where it lost the point
    valid[3, 4] = False
    weights = np.broadcast_to(np.diag([4.0, 1.0]), (T, P, 2, 2)).copy()
    weights[2, 1] = np.nan  # invalid entries are never looked at
    obs = observations_from_tracks(np.arange(T) * 0.05, tracks, valid, weights, sigma_px=2.0)
    assert [o.uv.shape[0] for o in obs] == [5, 5, 4, 4]
    assert obs[2].track_ids.tolist() == [0, 2, 3, 4]
    np.testing.assert_allclose(obs[1].W[0], np.diag([1.0, 0.25]))
    np.testing.assert_allclose(obs[2].uv, tracks[2][valid[2]])
    assert obs[3].t_s == pytest.approx(0.15)


def test_observations_from_tracks_rejects_bad_weights():
    tracks = np.zeros((2, 3, 2))
    valid = np.ones((2, 3), bool)
    weights = np.broadcast_to(np.eye(2), (2, 3, 2, 2)).copy()
    weights[1, 2] = [[1.0, 0.0], [0.0, -1.0]]
    with pytest.raises(ValueError, match=r"weights\[1, 2\] is not symmetric positive definite"):
        observations_from_tracks(np.array([0.0, 0.1]), tracks, valid, weights)
    with pytest.raises(ValueError, match="valid must have shape"):
        observations_from_tracks(np.array([0.0, 0.1]), tracks, valid[:, :2])


def test_normalised_information_matches_residual_change():
    """r_px = A r_n with A = [[fx, s], [0, fy]], so r_px^T W_px r_px = r_n^T (A^T W_px A) r_n."""
    K = np.array([[400.0, 3.0, 320.0], [0.0, 380.0, 240.0], [0.0, 0.0, 1.0]])
    W_px = np.array([[0.5, 0.1], [0.1, 0.3]])
    r_n = np.array([0.01, -0.02])
    r_px = K[:2, :2] @ r_n
    assert r_px @ W_px @ r_px == pytest.approx(r_n @ normalised_information(W_px, K) @ r_n)


def test_triangulate_tracks_exact_and_cheirality():
    """Exact projections give the point back (float32 solver: ~1e-5 relative); a point that is
    behind the cameras is flagged not ok."""
    K = np.array([[400.0, 0.0, 320.0], [0.0, 400.0, 240.0], [0.0, 0.0, 1.0]])
    # Cameras along x looking down +z (identity rotation), world-to-camera t = -c.
    centres = np.array([[0.0, 0, 0], [0.3, 0, 0], [0.6, 0.1, 0], [0.9, 0, 0.1]])
    T_cw = np.broadcast_to(np.eye(4), (4, 4, 4)).copy()
    T_cw[:, :3, 3] = -centres
    points = np.array([[0.5, 0.2, 5.0], [-0.3, 0.1, 3.0]])
    Xc = points[:, None, :] - centres[None]
    uv = np.einsum("ij,bnj->bni", K[:2, :2], Xc[..., :2] / Xc[..., 2:3]) + K[:2, 2]
    W = np.broadcast_to(np.eye(2), (2, 4, 2, 2))
    mask = np.ones((2, 4), bool)
    mask[1, 3] = False
    res = triangulate_tracks(
        uv, W, np.broadcast_to(T_cw, (2, 4, 4, 4)), mask, K, iterations=2, damping=0.1, min_depth=0.1, max_depth=100.0
    )
    assert res.ok.all()
    np.testing.assert_allclose(res.points, points, rtol=1e-4)
    assert np.all(res.reprojection_px[mask] < 1e-2) and np.all(np.isinf(res.reprojection_px[~mask]))
    # Points behind the cameras project to pixels too (x = X / Z with Z < 0); the lines meet
    # there, so the solver finds them, and the depth check must refuse them.
    behind = points * [1.0, 1.0, -1.0]
    Xc = behind[:, None, :] - centres[None]
    uv = np.einsum("ij,bnj->bni", K[:2, :2], Xc[..., :2] / Xc[..., 2:3]) + K[:2, 2]
    res = triangulate_tracks(
        uv, W, np.broadcast_to(T_cw, (2, 4, 4, 4)), mask, K, iterations=2, damping=0.1, min_depth=0.1, max_depth=100.0
    )
    assert not res.ok.any()
    assert np.all(np.isinf(res.reprojection_px))


def test_keyframe_parallax_ignores_pure_rotation():
    """A 10-degree pan moves every pixel by ~70 px but adds no baseline: not a keyframe.  The same
    pixels displaced by 12 px with no rotation are one; so is a frame sharing too few tracks."""
    from kltnet_jax.vio import FrameObservations, VioConfig
    from kltnet_jax.vio._keyframes import is_keyframe
    from tests.vio._scene import rot_y

    K = np.array([[400.0, 0.0, 320.0], [0.0, 400.0, 240.0], [0.0, 0.0, 1.0]])
    rng = np.random.default_rng(0)
    uv0 = rng.uniform([100, 100], [540, 380], (40, 2))
    ids = np.arange(40)
    W = np.broadcast_to(np.eye(2), (40, 2, 2))
    kf = FrameObservations(0.0, ids, uv0, W)
    R = rot_y(np.radians(10.0))  # keyframe camera -> current camera directions
    h = np.concatenate([uv0, np.ones((40, 1))], axis=1) @ np.linalg.inv(K).T @ R.T
    uv_rot = (h[:, :2] / h[:, 2:]) * 400.0 + [320.0, 240.0]
    cfg = VioConfig(keyframe_every=100, keyframe_parallax_px=10.0, keyframe_min_shared_tracks=20)
    assert np.mean(np.linalg.norm(uv_rot - uv0, axis=1)) > 50
    assert not is_keyframe(1, 0, FrameObservations(0.05, ids, uv_rot, W), kf, R, K, cfg)
    assert is_keyframe(1, 0, FrameObservations(0.05, ids, uv0 + [12.0, 0.0], W), kf, np.eye(3), K, cfg)
    assert not is_keyframe(1, 0, FrameObservations(0.05, ids, uv0 + [8.0, 0.0], W), kf, np.eye(3), K, cfg)
    few = FrameObservations(0.05, ids[:10], uv0[:10], W[:10])
    assert is_keyframe(1, 0, few, kf, np.eye(3), K, cfg)
    assert is_keyframe(100, 0, FrameObservations(5.0, ids, uv0, W), kf, np.eye(3), K, cfg)


def test_matched_trace_gives_every_w_kind_the_same_median_trace():
    """``SequenceRunConfig.match_trace``: W = I (trace 2), a learned-like anisotropic W and a
    Hessian-like W of another scale all come out at median trace 1, frame after frame, and the
    ratios within one kind are kept."""
    from kltnet_jax.vio._sequence import MedianTrace

    rng = np.random.default_rng(0)

    def aniso(n, scale):
        a = rng.uniform(0, np.pi, n)
        R = np.stack([np.cos(a), -np.sin(a), np.sin(a), np.cos(a)], -1).reshape(n, 2, 2)
        d = np.stack([rng.uniform(0.1, 1, n), rng.uniform(0.1, 1, n)], -1) * scale * rng.lognormal(0, 0.5, (n, 1))
        return np.einsum("nij,nj,nkj->nik", R, d, R)

    kinds = {
        "identity": lambda n: np.broadcast_to(np.eye(2), (n, 2, 2)),
        "learned": lambda n: aniso(n, 1.0),
        "hessian": lambda n: aniso(n, 37.0),
    }
    for name, make in kinds.items():
        m = MedianTrace()
        out = [m.normalise(make(n)) for n in (40, 55, 60, 3)]
        traces = np.concatenate([np.trace(w, axis1=-2, axis2=-1) for w in out[1:]])
        # Each frame is divided by the running median: the later frames' pooled median is ~1.
        assert abs(np.median(traces) - 1.0) < 0.15, (name, np.median(traces))
        first = out[0]
        t0 = np.trace(first, axis1=-2, axis2=-1)
        assert np.median(t0) == pytest.approx(1.0), name
    np.testing.assert_allclose(
        MedianTrace().normalise(np.broadcast_to(np.eye(2), (5, 2, 2))), np.eye(2)[None] / 2 + 0 * np.ones((5, 1, 1))
    )
    with pytest.raises(ValueError, match="median trace"):
        MedianTrace().normalise(np.zeros((4, 2, 2)))
