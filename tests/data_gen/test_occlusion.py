"""A panel passing in front of background points hides them in exactly the analytic frames."""

from __future__ import annotations

import numpy as np
from dg_helpers import CLEAN, TRACKS, H, K, W, pose, texture

from data_gen.gt import detect_features, track_points
from data_gen.scene import merge_scenes, single_quad_scene
from data_gen.sequence import render_sequence

WALL_Z, PANEL_Z = 6.0, 3.0
PANEL = (-0.2, -0.45, 0.5, 0.9)  # x0, y0, width, height at z = PANEL_Z


def test_occlusion_matches_analytic_geometry():
    """Camera looking along +z, sliding along x.  The segment from centre C_j to a wall point P
    meets the panel plane at Q = C_j + (PANEL_Z / WALL_Z)(P - C_j); P is hidden iff Q lies inside
    the panel rectangle.  Expected visibility = inside the 15 px margin and not hidden.  Pairs
    within 1.5 px of the panel's silhouette (the one-pixel band where the depth-map test is
    conservative by design) are left out; every other (frame, track) must agree exactly."""
    wall = single_quad_scene(
        [-8.0, -6.0, WALL_Z], [16.0, 0.0, 0.0], [0.0, 12.0, 0.0], texture("noise", 5), tiles=(8.0, 6.0)
    )
    x0, y0, w, h = PANEL
    panel = single_quad_scene([x0, y0, PANEL_Z], [w, 0.0, 0.0], [0.0, h, 0.0], texture("checker", 6))
    scene = merge_scenes(wall, panel)
    xs = np.linspace(-1.2, 1.2, 25)
    poses = np.stack([pose([0, 0, 0], [x, 0.0, 0.0]) for x in xs])
    seq = render_sequence(scene, K, poses, CLEAN, np.random.default_rng(0))

    pts = detect_features(seq.frames[0], seq.depth[0], TRACKS)
    tr = track_points(seq, pts, TRACKS)
    on_wall = np.abs(tr.points_world[:, 2] - WALL_Z) < 1e-3
    P = tr.points_world[on_wall]
    vis = tr.visible[:, on_wall]
    assert len(P) >= 30

    f = K[0, 0]
    C = poses[:, None, :3, 3]
    Q = C + (PANEL_Z / WALL_Z) * (P[None] - C)
    inside = (Q[..., 0] > x0) & (Q[..., 0] < x0 + w) & (Q[..., 1] > y0) & (Q[..., 1] < y0 + h)
    # Distance from Q to the rectangle's boundary, in pixels of the panel's image.
    dx = np.minimum(np.abs(Q[..., 0] - x0), np.abs(Q[..., 0] - x0 - w))
    dy = np.minimum(np.abs(Q[..., 1] - y0), np.abs(Q[..., 1] - y0 - h))
    in_x = (Q[..., 0] > x0) & (Q[..., 0] < x0 + w)
    in_y = (Q[..., 1] > y0) & (Q[..., 1] < y0 + h)
    edge = np.where(in_x & in_y, np.minimum(dx, dy), np.where(in_x, dy, np.where(in_y, dx, np.hypot(dx, dy))))
    near_edge = edge * f / PANEL_Z < 1.5

    u = f * (P[None, :, 0] - C[..., 0]) / WALL_Z + K[0, 2]
    v = f * (P[None, :, 1] - C[..., 1]) / WALL_Z + K[1, 2]
    in_margin = (u >= 15) & (u <= W - 16) & (v >= 15) & (v <= H - 16)
    expected = in_margin & ~inside

    judged = ~near_edge
    assert np.array_equal(vis[judged], expected[judged])
    hidden_judged = (inside & in_margin & judged).sum()
    print("judged", judged.sum(), "hidden", hidden_judged, "left out near the silhouette", near_edge.sum())
    assert hidden_judged >= 20 and (expected & judged).sum() >= 100
    # Some track is seen, hidden, then seen again.
    seq_pattern = [np.diff(vis[:, k].astype(int)) for k in range(vis.shape[1])]
    assert any((d == -1).any() and (d == 1).any() and np.argmax(d == -1) < np.argmax(d == 1) for d in seq_pattern)
