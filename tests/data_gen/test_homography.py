"""GT tracks on a single textured plane equal the analytic plane-induced homography."""

from __future__ import annotations

import numpy as np
from dg_helpers import CLEAN, TRACKS, H, K, W, pose, texture

from data_gen.gt import detect_features, sequence_flow, track_points
from data_gen.scene import single_quad_scene
from data_gen.sequence import render_sequence
from kltnet_jax.geometry import invert_pose


def test_tracks_match_plane_homography():
    """A plane ``n^T X = d`` in camera 0 and the relative pose ``X_j = R X_0 + t`` give
    ``X_j = (R + t n^T / d) X_0`` on the plane, so pixels map by ``H_j = K (R + t n^T / d) K^-1``
    (the issue's ``R - t n^T / d`` with the plane written ``n^T X + d = 0``).  GT tracks come
    from rendered depth + poses, an independent route; they must agree to < 0.01 px."""
    # World = camera 0.  A slanted plane through (0, 0, 4) filling the view.
    n_world = np.array([0.2, -0.15, -1.0])
    n_world /= np.linalg.norm(n_world)
    u_axis = np.cross(n_world, [0.0, 1.0, 0.0])
    u_axis /= np.linalg.norm(u_axis)
    v_axis = np.cross(u_axis, n_world)
    centre = np.array([0.0, 0.0, 4.0])
    scene = single_quad_scene(
        centre - 6 * u_axis - 6 * v_axis, 12 * u_axis, 12 * v_axis, texture("noise", 1), tiles=(6.0, 6.0)
    )
    poses = np.stack(
        [
            pose(0.04 * np.array([np.sin(j), 0.5 * j / 8, 0.3 * np.cos(j)]), [0.08 * j, -0.03 * j, 0.05 * j])
            for j in range(8)
        ]
    )
    poses[0] = np.eye(4)
    seq = render_sequence(scene, K, poses, CLEAN, np.random.default_rng(0))

    # The rendered depth itself is the analytic plane depth d / (n . K^-1 p).
    n, d = -n_world, float(-n_world @ centre)  # oriented so that d > 0 (camera 0 at the origin)
    assert d > 0
    ys, xs = np.mgrid[0:H, 0:W]
    rays = np.stack([xs, ys, np.ones_like(xs)], -1) @ np.linalg.inv(K).T
    np.testing.assert_allclose(seq.depth[0], d / (rays @ n), rtol=2e-6)

    pts = detect_features(seq.frames[0], seq.depth[0], TRACKS)
    assert len(pts) >= 40
    tr = track_points(seq, pts, TRACKS)
    T_cw = invert_pose(seq.T_world_cam)
    errs = []
    for j in range(1, len(seq)):
        T_j0 = T_cw[j] @ seq.T_world_cam[0]
        Hj = K @ (T_j0[:3, :3] + np.outer(T_j0[:3, 3], n) / d) @ np.linalg.inv(K)
        ph = np.concatenate([pts, np.ones((len(pts), 1))], 1) @ Hj.T
        expected = ph[:, :2] / ph[:, 2:]
        vis = tr.visible[j]
        assert vis.sum() >= 20
        errs.append(np.abs(tr.tracks[j][vis] - expected[vis]).max())
    print("max homography error per frame (px):", errs)
    assert max(errs) < 0.01, errs

    # Dense GT flow 0 -> 1 is the same homography at every valid pixel.
    flow, valid = sequence_flow(seq, 0)
    T_10 = T_cw[1] @ seq.T_world_cam[0]
    H1 = K @ (T_10[:3, :3] + np.outer(T_10[:3, 3], n) / d) @ np.linalg.inv(K)
    ph = np.stack([xs, ys, np.ones_like(xs)], -1) @ H1.T
    expected_flow = ph[..., :2] / ph[..., 2:] - np.stack([xs, ys], -1)
    assert valid.mean() > 0.9
    assert np.abs(flow[valid] - expected_flow[valid]).max() < 0.01
