"""Trajectory metrics against hand-made oracles.

A rigid transform of a trajectory has zero error once SE(3)-aligned (and zero RPE, which only
sees relative motion); a yaw + translation offset is exactly the 4-DoF gauge, a roll offset is
not; a uniform scale error ``eps`` on a straight constant-speed path gives RPE ``eps * v * delta``
for every pair.
"""

from __future__ import annotations

import numpy as np
import pytest

from kltnet_jax.vio import align_4dof, ate, plot_top_view, read_tum, rpe, trajectory_metrics, write_tum
from tests.vio._scene import rot_x, rot_y, rot_z


def _pose(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


@pytest.fixture
def reference():
    """A non-planar 3D path with turning orientation, 10 Hz for 6 s."""
    t = np.arange(60) / 10.0
    T = np.array(
        [_pose(rot_z(0.4 * s) @ rot_y(0.1 * np.sin(s)), [2 * np.cos(0.5 * s), np.sin(0.7 * s), 0.3 * s]) for s in t]
    )
    return t, T


def _apply(T_left, T):
    return np.einsum("ij,njk->nik", T_left, T)


def test_rigid_offset_vanishes_after_se3_alignment(reference):
    t, T = reference
    offset = _pose(rot_x(0.3) @ rot_z(0.8), [1.0, -2.0, 0.5])
    est = _apply(offset, T)
    aligned = ate(t, est, t, T, alignment="se3")
    assert aligned.rmse_m < 1e-9 and aligned.num_poses == 60
    # The alignment found is the inverse of the offset.
    np.testing.assert_allclose(aligned.alignment @ offset, np.eye(4), atol=1e-9)
    assert ate(t, est, t, T, alignment="none").rmse_m > 1.0
    assert rpe(t, est, t, T, delta=1.0, delta_unit="s").rmse_m < 1e-9


def test_yaw_offset_is_removed_by_4dof_roll_is_not(reference):
    t, T = reference
    yawed = _apply(_pose(rot_z(np.radians(25.0)), [0.5, 0.2, -0.3]), T)
    assert ate(t, yawed, t, T, alignment="4dof").rmse_m < 1e-9
    assert ate(t, yawed, t, T, alignment="none").rmse_m > 0.3
    rolled = _apply(_pose(rot_x(np.radians(10.0)), [0.0, 0.0, 0.0]), T)
    assert ate(t, rolled, t, T, alignment="4dof").rmse_m > 0.05
    assert ate(t, rolled, t, T, alignment="se3").rmse_m < 1e-9


def test_align_4dof_matches_brute_force(rng):
    """Closed form vs a yaw grid (the best translation for a given yaw is the centroid match)."""
    q = rng.normal(size=(40, 3)) * [3.0, 2.0, 0.5]
    p = (rot_z(-0.7) @ q.T).T + [1.0, 2.0, 3.0] + rng.normal(scale=0.1, size=q.shape)
    T = align_4dof(p, q)

    def cost(psi):
        R = rot_z(psi)
        tt = q.mean(0) - R @ p.mean(0)
        return np.sum(((R @ p.T).T + tt - q) ** 2)

    grid = np.radians(np.arange(-180.0, 180.0, 0.01))
    best = grid[np.argmin([cost(g) for g in grid])]
    psi = np.arctan2(T[1, 0], T[0, 0])
    assert abs(psi - best) < np.radians(0.02)
    assert np.sum(((T[:3, :3] @ p.T).T + T[:3, 3] - q) ** 2) <= cost(best) + 1e-9
    np.testing.assert_allclose(T[2, :3], [0.0, 0.0, 1.0])


def test_rpe_of_a_scale_error():
    """Straight line at 2 m/s, estimate scaled by 1.01: RPE over 1 s is 0.01 * 2 m for every pair."""
    t = np.arange(50) / 10.0
    T = np.array([_pose(np.eye(3), [2.0 * s, 0.0, 0.0]) for s in t])
    est = T.copy()
    est[:, :3, 3] *= 1.01
    r = rpe(t, est, t, T, delta=1.0, delta_unit="s")
    assert r.delta_frames == 10 and r.num_pairs == 40
    assert r.rmse_m == pytest.approx(0.02, abs=1e-12) and r.max_m == pytest.approx(0.02, abs=1e-12)
    assert rpe(t, est, t, T, delta=5, delta_unit="frames").mean_m == pytest.approx(0.01, abs=1e-12)


def test_association_by_timestamp(reference):
    """An estimate at every second reference time (1 ms late) is matched pose for pose."""
    t, T = reference
    offset = _pose(rot_z(0.2), [0.3, 0.0, 0.0])
    est_t, est = t[::2] + 1e-3, _apply(offset, T[::2])
    res = ate(est_t, est, t, T, alignment="se3", max_time_diff_s=0.01)
    assert res.num_poses == 30 and res.rmse_m < 1e-9
    m = trajectory_metrics(est_t, est, t, T)
    assert set(m) == {
        "ate_se3_rmse_m",
        "ate_4dof_rmse_m",
        "ate_unaligned_rmse_m",
        "rpe_trans_rmse_m",
        "num_poses",
        "path_length_m",
    }
    assert m["ate_4dof_rmse_m"] < 1e-9 and m["ate_unaligned_rmse_m"] > 0.1 and m["num_poses"] == 30


def test_metric_inputs_validated(reference):
    t, T = reference
    bad_t = t.copy()
    bad_t[3] = bad_t[2]
    with pytest.raises(ValueError, match="non-monotonic"):
        ate(bad_t, T, t, T)
    with pytest.raises(ValueError, match="alignment"):
        ate(t, T, t, T, alignment="sim3")


def test_tum_round_trip(tmp_path, reference):
    t, T = reference
    path = tmp_path / "traj.tum"
    write_tum(path, t + 1403636579.763555527, T)
    rows = path.read_text().strip().splitlines()
    assert len(rows) == 60 and len(rows[0].split()) == 8
    t2, T2 = read_tum(path)
    np.testing.assert_allclose(t2, t + 1403636579.763555527, rtol=0, atol=1e-6)
    np.testing.assert_allclose(T2, T, atol=1e-12)


def test_top_view_plot_is_a_png(tmp_path, reference):
    t, T = reference
    est = _apply(_pose(rot_z(0.05), [0.1, 0.0, 0.0]), T)
    out = plot_top_view(tmp_path / "fig" / "top.png", (t, T), {"estimate": (t, est)}, title="test")
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
