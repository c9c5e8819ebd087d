"""Readers for RGB-D + pose layouts users bring: TartanAir and Replica-style; both return a Sequence.

Output convention (DESIGN.md): camera x right, y down, z forward; ``T_world_cam`` camera-to-world;
z-depth metres float32 (0 = invalid).

TartanAir stores ``pose_left.txt`` rows ``tx ty tz qx qy qz qw`` (quaternion scalar last): the pose
of the camera *body* in NED axes (body x forward, y right, z down) relative to a NED world.  The
optical frame's axes expressed in body axes are ``x_opt = y_body``, ``y_opt = z_body``,
``z_opt = x_body``, i.e. ``v_body = M v_opt`` with ``M = [[0, 0, 1], [1, 0, 0], [0, 1, 0]]``, so

    T_world_cam = T_world_body @ [[M, 0], [0, 1]].

The world frame is left as TartanAir's NED frame (z down): ground truth only needs it to be
consistent.  TartanAir depth (``depth_left/*.npy``) is already z-depth in metres.

Replica-style (the NICE-SLAM layout): ``results/frame*.jpg|png`` colour, ``results/depth*.png``
16-bit depth with ``metres = value / depth_scale`` (6553.5 for Replica), and ``traj.txt`` with
one row-major 4x4 camera-to-world matrix (16 numbers) per line, already in the OpenCV camera
convention (x right, y down, z forward), so no axis change is applied.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .sequence import Sequence

TARTANAIR_K = np.array([[320.0, 0.0, 320.0], [0.0, 320.0, 240.0], [0.0, 0.0, 1.0]])
"""TartanAir's published pinhole for its 640x480 images."""
REPLICA_K = np.array([[600.0, 0.0, 599.5], [0.0, 600.0, 339.5], [0.0, 0.0, 1.0]])
"""Replica (NICE-SLAM renders, 1200x680) intrinsics."""
NED_FROM_OPTICAL = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
"""``M``: optical-frame vectors to NED body-frame vectors."""


def quaternion_to_rotation(q: np.ndarray) -> np.ndarray:
    """``(..., 4)`` quaternions ``(qx, qy, qz, qw)`` (normalised here) to ``(..., 3, 3)`` rotations."""
    q = np.asarray(q, np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def tartanair_pose_to_T_world_cam(rows: np.ndarray) -> np.ndarray:
    """``(T, 7)`` TartanAir pose rows to ``(T, 4, 4)`` optical-frame ``T_world_cam`` (see module doc)."""
    rows = np.asarray(rows, np.float64).reshape(-1, 7)
    T = np.tile(np.eye(4), (len(rows), 1, 1))
    T[:, :3, :3] = quaternion_to_rotation(rows[:, 3:]) @ NED_FROM_OPTICAL
    T[:, :3, 3] = rows[:, :3]
    return T


def _read_rgb(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise OSError(f"cannot read image {path}")
    return img[..., ::-1]


def _select(n: int, stride: int, max_frames: int | None) -> np.ndarray:
    idx = np.arange(0, n, stride)
    return idx if max_frames is None else idx[:max_frames]


def _check_counts(root: Path, **counts: int) -> None:
    if len(set(counts.values())) != 1:
        raise ValueError(f"{root}: mismatched frame counts {counts}")
    if next(iter(counts.values())) == 0:
        raise FileNotFoundError(f"{root}: no frames found")


def read_tartanair(
    root: str | Path, K: np.ndarray | None = None, *, stride: int = 1, max_frames: int | None = None
) -> Sequence:
    """A TartanAir trajectory folder (``image_left/``, ``depth_left/``, ``pose_left.txt``)."""
    root = Path(root)
    for need in ("image_left", "depth_left", "pose_left.txt"):
        if not (root / need).exists():
            raise FileNotFoundError(f"{root}: TartanAir layout needs {need}")
    images = sorted((root / "image_left").glob("*.png"))
    depths = sorted((root / "depth_left").glob("*.npy"))
    poses = np.loadtxt(root / "pose_left.txt", ndmin=2)
    _check_counts(root, images=len(images), depths=len(depths), poses=len(poses))
    idx = _select(len(images), stride, max_frames)
    frames = np.stack([_read_rgb(images[i]) for i in idx])
    depth = np.stack([np.load(depths[i]).astype(np.float32) for i in idx])
    return Sequence(
        frames,
        depth,
        np.asarray(TARTANAIR_K if K is None else K, np.float64),
        tartanair_pose_to_T_world_cam(poses[idx]),
    )


def read_replica(
    root: str | Path,
    K: np.ndarray | None = None,
    *,
    depth_scale: float = 6553.5,
    trajectory: str = "traj.txt",
    stride: int = 1,
    max_frames: int | None = None,
) -> Sequence:
    """A Replica-style folder: ``results/frame*`` colour, ``results/depth*.png`` 16-bit depth, 4x4 poses."""
    root = Path(root)
    res = root / "results"
    if not res.is_dir() or not (root / trajectory).exists():
        raise FileNotFoundError(f"{root}: Replica layout needs results/ and {trajectory}")
    images = sorted([*res.glob("frame*.jpg"), *res.glob("frame*.png")])
    depths = sorted(res.glob("depth*.png"))
    traj = np.loadtxt(root / trajectory, ndmin=2)
    if traj.shape[1] != 16:
        raise ValueError(f"{root / trajectory}: expected 16 numbers (a 4x4 matrix) per line, got {traj.shape[1]}")
    _check_counts(root, images=len(images), depths=len(depths), poses=len(traj))
    idx = _select(len(images), stride, max_frames)
    frames = np.stack([_read_rgb(images[i]) for i in idx])
    dep = []
    for i in idx:
        d = cv2.imread(str(depths[i]), cv2.IMREAD_UNCHANGED)
        if d is None or d.dtype != np.uint16:
            raise ValueError(f"{depths[i]}: expected a 16-bit depth PNG")
        dep.append(d.astype(np.float32) / np.float32(depth_scale))
    return Sequence(
        frames, np.stack(dep), np.asarray(REPLICA_K if K is None else K, np.float64), traj[idx].reshape(-1, 4, 4)
    )
