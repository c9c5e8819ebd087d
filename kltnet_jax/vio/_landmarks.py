"""Landmark initialisation: batched weighted triangulation with the project's own solver, then
parallax, cheirality and reprojection checks in float64 NumPy.

``kltnet_jax.geometry.triangulate_result`` (DLT + damped Gauss-Newton, weighted by per-view 2x2
``W`` in normalised coordinates) is called once per keyframe on every track that became ready,
padded to a few fixed shapes so that a sequence compiles it at most ``len(_BATCH_BUCKETS)`` times
(one call costs ~1 ms; a compile ~1 s, and tracing the solver another ~1 s per process even when
the compilation cache holds the program: :func:`warm_up_triangulation` does both before the first
frame).  It runs in JAX's default precision (float32 unless the
process enabled x64): the point only initialises the landmark, which GTSAM then refines in float64.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from kltnet_jax.geometry import triangulate_result

# Batch sizes the track count is padded to (larger batches are split).
_BATCH_BUCKETS = (16, 64, 256)


@dataclasses.dataclass(frozen=True)
class TriangulationBatch:
    """Outcome for ``B`` tracks with up to ``N`` keyframe views each.

    - ``points (B, 3)``: world points (meaningful where ``ok``).
    - ``ok (B,)``: solver valid, every view at depth in ``[min_depth, max_depth]``.
    - ``reprojection_px (B, N)``: pixel reprojection error of each view (``inf`` where masked
      or not ``ok``).
    """

    points: np.ndarray
    ok: np.ndarray
    reprojection_px: np.ndarray


def normalised_information(W_px: np.ndarray, K: np.ndarray) -> np.ndarray:
    """``W (..., 2, 2)`` for residuals in normalised coordinates, from pixel information.

    A pixel residual is ``A r_n`` with ``A = [[fx, s], [0, fy]]``, so ``W_n = A^T W_px A``.
    """
    A = K[:2, :2]
    return np.einsum("ji,...jk,kl->...il", A, W_px, A)


def ray_angles_deg(
    uv_a: np.ndarray, uv_b: np.ndarray, R_world_cam_a: np.ndarray, R_world_cam_b: np.ndarray, K_inv: np.ndarray
) -> np.ndarray:
    """Angle ``(B,)`` in degrees between the world-frame viewing rays of pixels ``uv_a (B, 2)`` and
    ``uv_b (B, 2)`` seen by cameras with rotations ``R_world_cam_a (B, 3, 3)``, ``R_world_cam_b``."""

    def rays(uv, R):
        h = np.concatenate([uv, np.ones_like(uv[:, :1])], axis=-1) @ K_inv.T
        r = np.einsum("bij,bj->bi", R, h)
        return r / np.linalg.norm(r, axis=-1, keepdims=True)

    c = np.sum(rays(uv_a, R_world_cam_a) * rays(uv_b, R_world_cam_b), axis=-1)
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def reprojection_errors_px(
    points: np.ndarray, T_cam_world: np.ndarray, uv: np.ndarray, K: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Pixel error ``|uv - pi(K, T_cam_world P)|`` and depth for matching leading dims.

    ``points (..., 3)``, ``T_cam_world (..., 4, 4)``, ``uv (..., 2)``; returns ``(err (...), z (...))``.
    A point behind the camera gets ``err = inf``.
    """
    Xc = np.einsum("...ij,...j->...i", T_cam_world[..., :3, :3], points) + T_cam_world[..., :3, 3]
    z = Xc[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        xn = Xc[..., :2] / z[..., None]
    proj = np.einsum("ij,...j->...i", K[:2, :2], xn) + K[:2, 2]
    err = np.linalg.norm(uv - proj, axis=-1)
    return np.where(z > 0, err, np.inf), z


def triangulate_tracks(
    uv: np.ndarray,
    W_px: np.ndarray,
    T_cam_world: np.ndarray,
    mask: np.ndarray,
    K: np.ndarray,
    *,
    iterations: int,
    damping: float,
    min_depth: float,
    max_depth: float,
) -> TriangulationBatch:
    """Triangulate ``B`` tracks at once.

    - ``uv (B, N, 2)`` pixels, ``W_px (B, N, 2, 2)`` pixel information, ``T_cam_world (B, N, 4, 4)``
      world-to-camera poses of each view, ``mask (B, N)`` which views exist.
    """
    B, N = mask.shape
    K_inv = np.linalg.inv(K)
    x = np.einsum("ij,bnj->bni", K_inv[:2], np.concatenate([uv, np.ones_like(uv[..., :1])], axis=-1))
    # Information of normalised residuals, at its true scale (~f^2 / sigma^2 ~ 1e5): next to it
    # the solver's fixed damping (0.1) is negligible, so its two Gauss-Newton steps approach the
    # W-weighted optimum rather than staying near the unweighted DLT point, as they would with
    # the tracker's median-normalised W (~I, where J^T W J ~ 1 / depth^2 is comparable to 0.1).
    W_n = normalised_information(W_px, K)
    x = np.where(mask[..., None], x, 0.0)
    W_n = np.where(mask[..., None, None], W_n, np.eye(2))
    R = T_cam_world[..., :3, :3]
    t = T_cam_world[..., :3, 3]

    points = np.zeros((B, 3))
    valid = np.zeros(B, bool)
    start = 0
    while start < B:
        n = min(B - start, _BATCH_BUCKETS[-1])
        size = next(b for b in _BATCH_BUCKETS if b >= n)
        sl = slice(start, start + n)
        pad = lambda a, fill, sl=sl, size=size, n=n: np.concatenate(
            [a[sl], np.broadcast_to(fill, (size - n,) + a.shape[1:])], axis=0
        )
        # Padding rows have every view masked: the solver flags them invalid, and they are dropped.
        res = triangulate_result(
            pad(x, 0.0).astype(np.float32),
            pad(R, np.eye(3)).astype(np.float32),
            pad(t, np.array([0.0, 0.0, 0.0])).astype(np.float32),
            pad(W_n, np.eye(2)).astype(np.float32),
            pad(mask, False),
            iterations=int(iterations),
            damping=float(damping),
        )
        points[sl] = np.asarray(res.point, np.float64)[:n]
        valid[sl] = np.asarray(res.valid)[:n]
        start += n

    err, z = reprojection_errors_px(points[:, None, :], T_cam_world, uv, K)
    depth_ok = np.all(~mask | ((z >= min_depth) & (z <= max_depth)), axis=1)
    ok = valid & depth_ok & np.all(np.isfinite(points), axis=1)
    err = np.where(mask & ok[:, None], err, np.inf)
    return TriangulationBatch(points=points, ok=ok, reprojection_px=err)


def warm_up_triangulation(n_views: int, K: np.ndarray, *, iterations: int, damping: float) -> None:
    """Trace and compile :func:`triangulate_tracks`' solver for every batch bucket with ``n_views``
    views (all-masked inputs, the padding rows' shape and dtypes), so that no keyframe pays for it."""
    for size in _BATCH_BUCKETS:
        triangulate_tracks(
            np.zeros((size, n_views, 2)),
            np.broadcast_to(np.eye(2), (size, n_views, 2, 2)),
            np.broadcast_to(np.eye(4), (size, n_views, 4, 4)),
            np.zeros((size, n_views), bool),
            K,
            iterations=iterations,
            damping=damping,
            min_depth=0.1,
            max_depth=1.0,
        )
