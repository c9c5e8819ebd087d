"""Weighted Gauss-Newton PnP in normalised coordinates (float64 NumPy).

Part of the downstream-estimator proxy: the paper's VIO is out of scope, so we measure what the
confidence weights are for, the accuracy of a weighted least-squares estimate.  The pose is the
world-to-camera ``(R, t)``; it minimises ``sum_i r_i^T W_i r_i`` with
``r_i = x_i - Pi(R X_i + t)``, updated as ``R <- exp([dw]) R``, ``t <- t + dt``.
"""

from __future__ import annotations

import cv2
import numpy as np

from kltnet_jax.geometry import rotation_from_axis_angle


def _skew(v: np.ndarray) -> np.ndarray:
    z = np.zeros_like(v[..., 0])
    return np.stack(
        [
            np.stack([z, -v[..., 2], v[..., 1]], -1),
            np.stack([v[..., 2], z, -v[..., 0]], -1),
            np.stack([-v[..., 1], v[..., 0], z], -1),
        ],
        -2,
    )


def pnp_init(X: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unweighted start: OpenCV's iterative PnP on normalised coordinates (identity intrinsics)."""
    ok, rvec, tvec = cv2.solvePnP(X.astype(np.float64), x.astype(np.float64), np.eye(3), None, flags=cv2.SOLVEPNP_EPNP)
    if not ok:
        raise RuntimeError("cv2.solvePnP failed")
    ok, rvec, tvec = cv2.solvePnP(
        X.astype(np.float64),
        x.astype(np.float64),
        np.eye(3),
        None,
        rvec,
        tvec,
        useExtrinsicGuess=True,
        flags=cv2.SOLVEPNP_ITERATIVE,
    )
    return cv2.Rodrigues(rvec)[0], tvec.reshape(3)


def weighted_pnp(
    X: np.ndarray,
    x: np.ndarray,
    W: np.ndarray | None = None,
    R0: np.ndarray | None = None,
    t0: np.ndarray | None = None,
    *,
    iterations: int = 10,
) -> tuple[np.ndarray, np.ndarray]:
    """Pose ``(R, t)`` from world points ``X (N, 3)``, normalised observations ``x (N, 2)`` and
    weights ``W (N, 2, 2)`` (identity when None), by Gauss-Newton from ``(R0, t0)``
    (OpenCV's unweighted PnP when None).  Needs ``N >= 4``."""
    X, x = np.asarray(X, np.float64), np.asarray(x, np.float64)
    N = len(X)
    if X.shape != (N, 3) or x.shape != (N, 2) or N < 4:
        raise ValueError(f"weighted_pnp: need X (N, 3), x (N, 2) with N >= 4, got {X.shape}, {x.shape}")
    W = np.broadcast_to(np.eye(2), (N, 2, 2)) if W is None else np.asarray(W, np.float64)
    if R0 is None or t0 is None:
        R0, t0 = pnp_init(X, x)
    R, t = np.array(R0, np.float64), np.array(t0, np.float64)
    for _ in range(iterations):
        Xc = X @ R.T + t
        z = Xc[:, 2]
        if np.any(z <= 1e-9):
            break
        r = x - Xc[:, :2] / z[:, None]
        # d Pi / d Xc
        Jp = np.zeros((N, 2, 3))
        Jp[:, 0, 0] = 1 / z
        Jp[:, 1, 1] = 1 / z
        Jp[:, 0, 2] = -Xc[:, 0] / z**2
        Jp[:, 1, 2] = -Xc[:, 1] / z**2
        # d Xc / d(dw, dt) for R <- exp(dw) R, t <- t + dt: Xc' = exp(dw) R X + t + dt ~ Xc + dw x (R X) + dt
        RX = X @ R.T
        Jx = np.concatenate([-_skew(RX), np.broadcast_to(np.eye(3), (N, 3, 3))], axis=2)
        J = Jp @ Jx  # (N, 2, 6) Jacobian of the projection; residual Jacobian is -J
        H = np.einsum("nai,nab,nbj->ij", J, W, J)
        g = np.einsum("nai,nab,nb->i", J, W, r)
        try:
            delta = np.linalg.solve(H + 1e-12 * np.eye(6), g)
        except np.linalg.LinAlgError:
            break
        R = rotation_from_axis_angle(delta[:3]) @ R
        t = t + delta[3:]
    return R, t


def pose_error(R: np.ndarray, t: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray) -> tuple[float, float]:
    """Rotation error (degrees) and camera-centre error (world units) of world-to-camera poses."""
    dR = R @ R_gt.T
    angle = np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1.0, 1.0)))
    c, c_gt = -R.T @ t, -R_gt.T @ t_gt
    return float(angle), float(np.linalg.norm(c - c_gt))
