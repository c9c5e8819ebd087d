"""Pinhole camera helpers: pixels <-> normalised coordinates, projection, poses.

Conventions (DESIGN.md): pixel coordinates are ``(x, y)`` = (column, row) with pixel centres at
integer values; ``T_cam_world`` maps world points into the camera (the paper's ``M_j = [R | t]``),
``T_world_cam`` is its inverse (what trajectory files store).  Projection is
``X_c = R P + t`` and ``Pi(P) = X_c[:2] / X_c[2]``.

Every function accepts NumPy or JAX arrays and returns the same kind, so ground truth can be
computed in NumPy float64 and models can call the same code under ``jit``.
"""

from __future__ import annotations

from typing import Any

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float


def _xp(*arrays: Any):
    """NumPy when every input is a NumPy array (or scalar), else jax.numpy."""
    if all(isinstance(a, (np.ndarray, np.generic, float, int)) for a in arrays):
        return np
    return jnp


def pixel_to_normalized(
    p: Float[Array | np.ndarray, "... 2"], K: Float[Array | np.ndarray, "3 3"]
) -> Float[Array | np.ndarray, "... 2"]:
    """``x_n = K^-1 [u, v, 1]`` (first two entries) for pixels ``p = (u, v)``."""
    xp = _xp(p, K)
    fx, fy, cx, cy, skew = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    y = (p[..., 1] - cy) / fy
    x = (p[..., 0] - cx - skew * y) / fx
    return xp.stack([x, y], axis=-1)


def normalized_to_pixel(
    x: Float[Array | np.ndarray, "... 2"], K: Float[Array | np.ndarray, "3 3"]
) -> Float[Array | np.ndarray, "... 2"]:
    """Inverse of :func:`pixel_to_normalized`: ``K [x, y, 1]`` (first two entries)."""
    xp = _xp(x, K)
    u = K[0, 0] * x[..., 0] + K[0, 1] * x[..., 1] + K[0, 2]
    v = K[1, 1] * x[..., 1] + K[1, 2]
    return xp.stack([u, v], axis=-1)


def normalized_jacobian_scale(K: Float[Array | np.ndarray, "3 3"]) -> Float[Array | np.ndarray, "2"]:
    """Pixels per normalised unit along x and y (``fx, fy``) for converting error magnitudes."""
    xp = _xp(K)
    return xp.stack([K[0, 0], K[1, 1]])


def transform_points(
    T: Float[Array | np.ndarray, "*pose 4 4"], P: Float[Array | np.ndarray, "... 3"]
) -> Float[Array | np.ndarray, "... 3"]:
    """Apply a rigid transform ``T = [R t; 0 1]`` to points: ``R P + t``."""
    xp = _xp(T, P)
    R, t = T[..., :3, :3], T[..., :3, 3]
    return xp.einsum("...ij,...j->...i", R, P) + t


def project(
    P: Float[Array | np.ndarray, "... 3"],
    R: Float[Array | np.ndarray, "... 3 3"],
    t: Float[Array | np.ndarray, "... 3"],
) -> tuple[Float[Array | np.ndarray, "... 2"], Float[Array | np.ndarray, "..."]]:
    """Project world points with a world-to-camera pose ``(R, t)``.

    Returns the normalised coordinates ``X_c[:2] / X_c[2]`` and the depth ``X_c[2]``.  No guard is
    applied to the depth: callers decide what a point behind the camera means.
    """
    xp = _xp(P, R, t)
    Xc = xp.einsum("...ij,...j->...i", R, P) + t
    return Xc[..., :2] / Xc[..., 2:3], Xc[..., 2]


def project_to_pixels(
    P: Float[Array | np.ndarray, "... 3"],
    K: Float[Array | np.ndarray, "3 3"],
    T_cam_world: Float[Array | np.ndarray, "... 4 4"],
) -> tuple[Float[Array | np.ndarray, "... 2"], Float[Array | np.ndarray, "..."]]:
    """World points to pixels ``(u, v)`` and z-depth in the camera of ``T_cam_world``."""
    x, z = project(P, T_cam_world[..., :3, :3], T_cam_world[..., :3, 3])
    return normalized_to_pixel(x, K), z


def backproject(
    p: Float[Array | np.ndarray, "... 2"], depth: Float[Array | np.ndarray, "..."], K: Float[Array | np.ndarray, "3 3"]
) -> Float[Array | np.ndarray, "... 3"]:
    """Pixels with z-depth to camera-frame points ``depth * [x_n, y_n, 1]``."""
    xp = _xp(p, depth, K)
    x = pixel_to_normalized(p, K)
    ones = xp.ones_like(x[..., :1])
    return xp.concatenate([x, ones], axis=-1) * depth[..., None]


def invert_pose(T_a_b: Float[Array | np.ndarray, "... 4 4"]) -> Float[Array | np.ndarray, "... 4 4"]:
    """``T_b_a`` from ``T_a_b`` for rigid transforms (uses ``R^T``, not a general inverse)."""
    xp = _xp(T_a_b)
    R, t = T_a_b[..., :3, :3], T_a_b[..., :3, 3]
    Rt = xp.swapaxes(R, -1, -2)
    t_inv = -xp.einsum("...ij,...j->...i", Rt, t)
    return make_pose(Rt, t_inv)


def compose_poses(
    T_a_b: Float[Array | np.ndarray, "... 4 4"], T_b_c: Float[Array | np.ndarray, "... 4 4"]
) -> Float[Array | np.ndarray, "... 4 4"]:
    """``T_a_c = T_a_b @ T_b_c``."""
    return T_a_b @ T_b_c


def make_pose(
    R: Float[Array | np.ndarray, "... 3 3"], t: Float[Array | np.ndarray, "... 3"]
) -> Float[Array | np.ndarray, "... 4 4"]:
    """Stack a rotation and a translation into a homogeneous ``4 x 4`` transform."""
    xp = _xp(R, t)
    top = xp.concatenate([R, t[..., :, None]], axis=-1)
    bottom = xp.broadcast_to(xp.asarray([0.0, 0.0, 0.0, 1.0], dtype=top.dtype), top.shape[:-2] + (1, 4))
    return xp.concatenate([top, bottom], axis=-2)


def pose_to_Rt(
    T_cam_world: Float[Array | np.ndarray, "... 4 4"],
) -> tuple[Float[Array | np.ndarray, "... 3 3"], Float[Array | np.ndarray, "... 3"]]:
    """Split a world-to-camera transform into the ``(R, t)`` that :func:`project` takes."""
    return T_cam_world[..., :3, :3], T_cam_world[..., :3, 3]


def intrinsics(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """A pinhole ``K`` (float64 NumPy)."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def rotation_from_axis_angle(w: Float[Array | np.ndarray, "... 3"]) -> Float[Array | np.ndarray, "... 3 3"]:
    """Rodrigues' formula, stable at zero angle."""
    xp = _xp(w)
    theta2 = xp.sum(w * w, axis=-1)[..., None, None]
    small = theta2 < 1e-12
    theta2_safe = xp.where(small, 1.0, theta2)
    theta = xp.sqrt(theta2_safe)
    a = xp.where(small, 1.0 - theta2 / 6.0, xp.sin(theta) / theta)
    b = xp.where(small, 0.5 - theta2 / 24.0, (1.0 - xp.cos(theta)) / theta2_safe)
    zero = xp.zeros_like(w[..., 0])
    Wx = xp.stack(
        [
            xp.stack([zero, -w[..., 2], w[..., 1]], axis=-1),
            xp.stack([w[..., 2], zero, -w[..., 0]], axis=-1),
            xp.stack([-w[..., 1], w[..., 0], zero], axis=-1),
        ],
        axis=-2,
    )
    eye = xp.broadcast_to(xp.eye(3, dtype=Wx.dtype), Wx.shape)
    return eye + a * Wx + b * (Wx @ Wx)
