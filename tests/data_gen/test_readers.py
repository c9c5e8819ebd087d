"""Readers on tiny fixtures written here: TartanAir (NED) and Replica-style layouts."""

from __future__ import annotations

import cv2
import numpy as np
from dg_helpers import TRACKS

from data_gen.gt import track_points
from data_gen.readers import NED_FROM_OPTICAL, TARTANAIR_K, quaternion_to_rotation, read_replica, read_tartanair
from kltnet_jax.geometry import invert_pose, project_to_pixels

# NED body poses: position, quaternion (qx, qy, qz, qw) -- small yaw/pitch/roll changes.
POSES = np.array(
    [
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0],
        [0.3, 0.1, -0.05, 0.0, 0.0, np.sin(0.05), np.cos(0.05)],
        [0.6, 0.25, -0.1, np.sin(0.03) * 0.6, np.sin(0.03) * 0.8, 0.0, np.cos(0.03)],
    ]
)
GROUND_Z = 1.5  # NED: the ground 1.5 m below the start (z down)


def _ground_depth(row: np.ndarray, K: np.ndarray, W: int, H: int) -> np.ndarray:
    """Analytic z-depth of the NED ground plane z = GROUND_Z (sky = far)."""
    R_wb = quaternion_to_rotation(row[3:])
    ys, xs = np.mgrid[0:H, 0:W]
    r_opt = np.stack([xs, ys, np.ones_like(xs)], -1) @ np.linalg.inv(K).T  # z_opt = 1
    d_world = r_opt @ (R_wb @ NED_FROM_OPTICAL).T
    with np.errstate(divide="ignore"):
        lam = (GROUND_Z - row[2]) / d_world[..., 2]
    return np.where(lam > 0, lam, 1000.0).astype(np.float32)


def _write_tartanair(root, W=640, H=480):
    (root / "image_left").mkdir(parents=True)
    (root / "depth_left").mkdir()
    rng = np.random.default_rng(0)
    for i, row in enumerate(POSES):
        cv2.imwrite(str(root / "image_left" / f"{i:06d}_left.png"), rng.integers(0, 255, (H, W, 3), np.uint8))
        np.save(root / "depth_left" / f"{i:06d}_left_depth.npy", _ground_depth(row, TARTANAIR_K, W, H))
    np.savetxt(root / "pose_left.txt", POSES)


def test_tartanair_ned_conversion_matches_analytic_projection(tmp_path):
    """In NED body axes (x forward, y right, z down) a point P_b = R_wb^T (P_w - t) projects to
    ``u = fx P_b.y / P_b.x + cx``, ``v = fy P_b.z / P_b.x + cy`` with depth ``P_b.x``.  The reader's
    optical-frame ``T_world_cam`` must give the same pixels and depth through the standard projection."""
    _write_tartanair(tmp_path)
    seq = read_tartanair(tmp_path)
    assert seq.frames.shape == (3, 480, 480 * 4 // 3, 3) and seq.depth.dtype == np.float32
    Pw = np.array([[4.0, 0.5, 1.0], [6.0, -1.0, -0.5], [3.0, 0.8, 0.2]])
    fx, fy, cx, cy = TARTANAIR_K[0, 0], TARTANAIR_K[1, 1], TARTANAIR_K[0, 2], TARTANAIR_K[1, 2]
    for j, row in enumerate(POSES):
        Pb = (Pw - row[:3]) @ quaternion_to_rotation(row[3:])
        expected = np.stack([fx * Pb[:, 1] / Pb[:, 0] + cx, fy * Pb[:, 2] / Pb[:, 0] + cy], -1)
        pix, z = project_to_pixels(Pw, seq.K, invert_pose(seq.T_world_cam[j]))
        np.testing.assert_allclose(pix, expected, atol=1e-9)
        np.testing.assert_allclose(z, Pb[:, 0], atol=1e-12)
        np.testing.assert_allclose(seq.T_world_cam[j, :3, :3] @ seq.T_world_cam[j, :3, :3].T, np.eye(3), atol=1e-12)


def test_tartanair_gt_tracks_follow_the_ground(tmp_path):
    """GT tracking on a reader's output (not our renderer): ground pixels re-projected through
    depth + poses land where the analytic ground plane projects, and are visible."""
    _write_tartanair(tmp_path)
    seq = read_tartanair(tmp_path)
    pts = np.array([[320.0, 330.0], [200.0, 310.0], [450.0, 320.0], [300.0, 300.0]])
    tr = track_points(seq, pts, TRACKS)
    np.testing.assert_allclose(tr.points_world[:, 2], GROUND_Z, atol=1e-4)
    assert tr.visible.all()
    for j in range(len(seq)):
        pix, _ = project_to_pixels(tr.points_world, seq.K, invert_pose(seq.T_world_cam[j]))
        np.testing.assert_allclose(tr.tracks[j], pix, atol=1e-3)
    assert np.all(tr.max_parallax > 0)


def test_replica_layout(tmp_path):
    res = tmp_path / "results"
    res.mkdir()
    rng = np.random.default_rng(1)
    H, W, scale = 34, 60, 6553.5
    depth_m = rng.uniform(0.5, 5.0, (2, H, W))
    traj = []
    for i in range(2):
        rgb = rng.integers(0, 255, (H, W, 3), np.uint8)
        cv2.imwrite(str(res / f"frame{i:06d}.png"), rgb[..., ::-1])
        cv2.imwrite(str(res / f"depth{i:06d}.png"), np.rint(depth_m[i] * scale).astype(np.uint16))
        T = np.eye(4)
        T[:3, 3] = [0.1 * i, 0.0, 0.2 * i]
        traj.append(T.reshape(-1))
    np.savetxt(tmp_path / "traj.txt", np.array(traj))
    K = np.array([[50.0, 0, 29.5], [0, 50.0, 16.5], [0, 0, 1]])
    seq = read_replica(tmp_path, K)
    assert seq.frames.shape == (2, H, W, 3) and seq.frames[1].dtype == np.uint8
    assert np.abs(seq.depth - depth_m).max() <= 0.5 / scale + 1e-6
    np.testing.assert_allclose(seq.T_world_cam[1, :3, 3], [0.1, 0.0, 0.2])
    np.testing.assert_array_equal(seq.frames[0], cv2.imread(str(res / "frame000000.png"))[..., ::-1])
