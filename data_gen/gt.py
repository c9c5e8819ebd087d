"""Ground-truth tracks and dense flow from depth + pose; works for any RGB-D + pose Sequence.

Conventions (DESIGN.md): pixel centres at integer ``(x, y)`` = (column, row); z-depth in metres;
``T_world_cam`` camera-to-world.  All geometry runs in float64.

Visibility of a 3-D point in frame j (the same test for tracks and for dense flow):

1. in front: camera-frame depth ``z > 0``;
2. inside the image with a border: ``margin <= x <= W - 1 - margin`` (and the same for y), so a
   31x31 patch centred on the track fits (``margin = 15``); dense flow uses ``margin = 0``;
3. not occluded: each of the four depth-map pixels around the projection (the bilinear
   neighbourhood ``floor(x) .. floor(x) + 1``) is valid and not closer than the point by more than
   ``depth_abs_tol + depth_rel_tol * z``.  A neighbour *behind* the point (e.g. the background next
   to a foreground edge) does not occlude it; a neighbour in front does.  The test is therefore
   conservative within one pixel of an occluding edge, where ground truth is ambiguous anyway.

Points whose 3x3 depth neighbourhood in the source frame spans more than ``edge_rel_tol * z``
lie on a depth discontinuity and are rejected (their depth, hence their 3-D point, is ambiguous).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import cv2
import numpy as np
from jaxtyping import Bool, Float

from kltnet_jax.geometry import backproject, invert_pose, project_to_pixels, transform_points

from .config import TrackConfig
from .sequence import Sequence


@dataclasses.dataclass(frozen=True)
class Tracks:
    """Ground-truth tracks of features detected in frame 0."""

    tracks: Float[np.ndarray, "T P 2"]
    """Projected positions (pixels, float32); NaN where the point is behind the camera."""
    visible: Bool[np.ndarray, "T P"]
    """Visibility (in front, inside the patch margin, not occluded); compute_tracks keeps only tracks visible in
    frame 0."""
    parallax: Float[np.ndarray, "T P"]
    """Angle (radians, float32) between the frame-0 viewing ray and frame j's, both through the point."""
    points_world: Float[np.ndarray, "P 3"]
    """The tracked 3-D points (float64, world frame)."""

    @property
    def max_parallax(self) -> np.ndarray:
        """``(P,)`` largest parallax over the frames where the track is visible (radians)."""
        return np.where(self.visible, self.parallax, 0.0).max(axis=0)


def depth_valid(depth: np.ndarray) -> np.ndarray:
    """Valid z-depth: finite and positive."""
    return np.isfinite(depth) & (depth > 0)


def depth_edges(depth: Float[np.ndarray, "H W"], rel_tol: float) -> Bool[np.ndarray, "H W"]:
    """Pixels whose 3x3 depth neighbourhood spans more than ``rel_tol * depth`` (or holds invalid depth)."""
    valid = depth_valid(depth)
    d = np.where(valid, depth, 0.0).astype(np.float32)
    kernel = np.ones((3, 3), np.uint8)
    hi = cv2.dilate(d, kernel, borderType=cv2.BORDER_REPLICATE)
    lo = cv2.erode(np.where(valid, d, np.inf).astype(np.float32), kernel, borderType=cv2.BORDER_REPLICATE)
    return ~valid | ~np.isfinite(lo) | (hi - lo > rel_tol * d)


def visible_in(
    pix: Float[np.ndarray, "... 2"],
    z: Float[np.ndarray, "..."],
    depth: Float[np.ndarray, "H W"],
    margin: float,
    abs_tol: float,
    rel_tol: float,
) -> Bool[np.ndarray, "..."]:
    """The module's visibility test for points projected to ``pix`` with camera depth ``z``."""
    H, W = depth.shape
    x, y = pix[..., 0], pix[..., 1]
    ok = np.isfinite(x) & np.isfinite(y) & (z > 0)
    ok &= (x >= margin) & (x <= W - 1 - margin) & (y >= margin) & (y <= H - 1 - margin)
    xs, ys = np.where(ok, x, 0.0), np.where(ok, y, 0.0)
    x0 = np.clip(np.floor(xs).astype(np.int64), 0, W - 1)
    y0 = np.clip(np.floor(ys).astype(np.int64), 0, H - 1)
    # Min over each 2x2 neighbourhood in one pass (invalid depth -> -inf fails the test), so one
    # gather per point replaces four.
    d = np.where(depth_valid(depth), depth, -np.inf).astype(np.float32)
    nbr_min = cv2.erode(d, np.ones((2, 2), np.uint8), anchor=(0, 0), borderType=cv2.BORDER_REPLICATE)
    ok &= np.take(nbr_min.reshape(-1), y0 * W + x0) >= z - (abs_tol + rel_tol * z)
    return ok


def detect_features(image: np.ndarray, depth: Float[np.ndarray, "H W"], cfg: TrackConfig) -> Float[np.ndarray, "P 2"]:
    """GFTT corners ``(x, y)`` (float64) away from the border, invalid depth and depth edges."""
    gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    H, W = depth.shape
    mask = ~depth_edges(depth, cfg.edge_rel_tol)
    m = int(np.ceil(cfg.margin))
    mask[:m], mask[H - m :], mask[:, :m], mask[:, W - m :] = False, False, False, False
    pts = cv2.goodFeaturesToTrack(
        np.ascontiguousarray(gray),
        maxCorners=cfg.max_corners,
        qualityLevel=cfg.quality,
        minDistance=cfg.min_distance,
        mask=mask.astype(np.uint8),
        blockSize=cfg.block_size,
    )
    return np.zeros((0, 2)) if pts is None else pts.reshape(-1, 2).astype(np.float64)


def _lookup_depth(depth: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Depth at the nearest pixel centre (GFTT returns pixel centres, so this is exact there)."""
    H, W = depth.shape
    xi = np.clip(np.rint(pts[:, 0]).astype(np.int64), 0, W - 1)
    yi = np.clip(np.rint(pts[:, 1]).astype(np.int64), 0, H - 1)
    return depth[yi, xi].astype(np.float64)


def track_points(seq: Sequence, points0: Float[np.ndarray, "P 2"], cfg: TrackConfig = TrackConfig()) -> Tracks:
    """Project frame-0 pixels ``points0`` (with their frame-0 depth) into every frame; no filtering."""
    K, T_wc = np.asarray(seq.K, np.float64), np.asarray(seq.T_world_cam, np.float64)
    z0 = _lookup_depth(seq.depth[0], points0)
    P = transform_points(T_wc[0], backproject(points0.astype(np.float64), z0, K))
    T_cw = invert_pose(T_wc)
    pix, z = project_to_pixels(P[None], K, T_cw[:, None])  # (T, P, 2), (T, P)
    visible = np.stack(
        [
            visible_in(pix[j], z[j], seq.depth[j], cfg.margin, cfg.depth_abs_tol, cfg.depth_rel_tol)
            for j in range(len(seq))
        ]
    )
    rays = P[None] - T_wc[:, None, :3, 3]
    r0 = rays[:1]
    cross = np.linalg.norm(np.cross(r0, rays), axis=-1)
    parallax = np.arctan2(cross, np.einsum("tpi,tpi->tp", np.broadcast_to(r0, rays.shape), rays))
    tracks = np.where((z > 0)[..., None], pix, np.nan).astype(np.float32)
    return Tracks(tracks, visible, parallax.astype(np.float32), P)


def compute_tracks(seq: Sequence, cfg: TrackConfig = TrackConfig()) -> Tracks:
    """GFTT in frame 0, back-projection, reprojection, visibility, then the parallax/length filter."""
    pts = detect_features(seq.frames[0], seq.depth[0], cfg)
    tr = track_points(seq, pts, cfg)
    keep = tr.visible[0] & (tr.visible.sum(0) >= cfg.min_visible)
    keep &= tr.max_parallax >= np.deg2rad(cfg.min_parallax)
    return Tracks(tr.tracks[:, keep], tr.visible[:, keep], tr.parallax[:, keep], tr.points_world[keep])


def gt_flow(
    depth0: Float[np.ndarray, "H W"],
    depth1: Float[np.ndarray, "H W"],
    K: Float[np.ndarray, "3 3"],
    T_world_cam0: Float[np.ndarray, "4 4"],
    T_world_cam1: Float[np.ndarray, "4 4"],
    cfg: TrackConfig = TrackConfig(),
) -> tuple[Float[np.ndarray, "H W 2"], Bool[np.ndarray, "H W"]]:
    """Dense flow (full-resolution pixels, float32) from frame 0 to frame 1 and its validity mask.

    ``flow[y, x]`` is where pixel ``(x, y)`` of frame 0 lands in frame 1 minus ``(x, y)``.  Valid
    where frame-0 depth is valid and not on a depth edge, and the point passes the visibility test
    of this module in frame 1 with ``margin = 0``.  Invalid entries are 0.
    """
    H, W = depth0.shape
    K = np.asarray(K, np.float64)
    ys, xs = np.mgrid[0:H, 0:W]
    pix0 = np.stack([xs, ys], -1).astype(np.float64)
    z0 = depth0.astype(np.float64)
    ok0 = ~depth_edges(depth0, cfg.edge_rel_tol)
    T_1_0 = invert_pose(np.asarray(T_world_cam1, np.float64)) @ np.asarray(T_world_cam0, np.float64)
    P0 = backproject(pix0, np.where(ok0, z0, 1.0), K)
    pix1, z1 = project_to_pixels(P0, K, T_1_0)
    valid = ok0 & visible_in(pix1, z1, depth1, 0.0, cfg.depth_abs_tol, cfg.depth_rel_tol)
    flow = np.where(valid[..., None], pix1 - pix0, 0.0).astype(np.float32)
    return flow, valid


def sequence_flow(
    seq: Sequence, i: int, cfg: TrackConfig = TrackConfig()
) -> tuple[Float[np.ndarray, "H W 2"], Bool[np.ndarray, "H W"]]:
    """GT flow from frame ``i`` to frame ``i + 1`` of ``seq`` (full-resolution pixels)."""
    return gt_flow(seq.depth[i], seq.depth[i + 1], seq.K, seq.T_world_cam[i], seq.T_world_cam[i + 1], cfg)


class FrontEndOutput(NamedTuple):
    """One frame of an online front end, the fields of ``kltnet_jax.tracker.TrackerOutput``
    (``C`` slots): ``ids (C,)`` (-1 empty), ``positions (C, 2)``, ``weights (C, 2, 2)`` (I),
    ``valid (C,)``, ``new (C,)`` (born in this frame)."""

    ids: np.ndarray
    positions: np.ndarray
    weights: np.ndarray
    valid: np.ndarray
    new: np.ndarray


class GroundTruthFrontEnd:
    """An oracle feature tracker over a generated sequence: the exact projections of 3-D scene
    points, refilled each frame like VINS-Mono's front end (GFTT corners of the current frame at
    least ``cfg.min_distance`` px from the live tracks, back-projected with the true depth), and
    dropped when the visibility test above fails (out of view or occluded).

    ``noise_px`` adds white Gaussian pixel noise (seeded).  ``init(frame)`` / ``step(state,
    frame)`` follow the tracker's online API; the frames passed in are only counted, the truth
    comes from ``seq`` (depth, poses, intrinsics).
    """

    def __init__(
        self, seq: Sequence, capacity: int = 150, cfg: TrackConfig = TrackConfig(), noise_px: float = 0.0, seed: int = 0
    ):
        self.seq, self.capacity, self.cfg = seq, capacity, cfg
        self.noise_px, self.rng = float(noise_px), np.random.default_rng(seed)
        self.K = np.asarray(seq.K, np.float64)
        self.T_cw = invert_pose(np.asarray(seq.T_world_cam, np.float64))

    def _frame(self, j: int, points: np.ndarray, ids: np.ndarray, next_id: int):
        cfg, depth = self.cfg, self.seq.depth[j]
        pix, z = project_to_pixels(points, self.K, self.T_cw[j]) if len(points) else (np.zeros((0, 2)), np.zeros(0))
        keep = visible_in(pix, z, depth, cfg.margin, cfg.depth_abs_tol, cfg.depth_rel_tol)
        points, ids, pix = points[keep], ids[keep], pix[keep]
        n_new = self.capacity - len(points)
        fresh = np.zeros((0, 2))
        if n_new > 0:
            cand = detect_features(self.seq.frames[j], depth, dataclasses.replace(cfg, max_corners=4 * self.capacity))
            if len(cand) and len(pix):
                d = np.linalg.norm(cand[:, None] - pix[None], axis=-1).min(axis=1)
                cand = cand[d >= cfg.min_distance]
            fresh = cand[:n_new]
        P_new = transform_points(
            np.asarray(self.seq.T_world_cam[j], np.float64), backproject(fresh, _lookup_depth(depth, fresh), self.K)
        )
        new_ids = np.arange(next_id, next_id + len(fresh))
        points = np.concatenate([points, P_new])
        ids = np.concatenate([ids, new_ids]).astype(np.int64)
        pos = np.concatenate([pix, fresh])
        if self.noise_px > 0:
            pos = pos + self.rng.normal(0.0, self.noise_px, pos.shape)
        C, n = self.capacity, len(ids)
        out = FrontEndOutput(
            np.full(C, -1, np.int32),
            np.zeros((C, 2), np.float32),
            np.broadcast_to(np.eye(2, dtype=np.float32), (C, 2, 2)).copy(),
            np.zeros(C, bool),
            np.zeros(C, bool),
        )
        out.ids[:n], out.positions[:n], out.valid[:n] = ids, pos, True
        out.new[len(ids) - len(fresh) : n] = True
        return (j, points, ids, next_id + len(fresh)), out

    def init(self, frame=None):
        return self._frame(0, np.zeros((0, 3)), np.zeros(0, np.int64), 0)

    def step(self, state, frame=None):
        j, points, ids, next_id = state
        if j + 1 >= len(self.seq):
            raise ValueError(f"GroundTruthFrontEnd: the sequence has {len(self.seq)} frames")
        return self._frame(j + 1, points, ids, next_id)
