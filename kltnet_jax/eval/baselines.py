"""Classical baselines with the same interface as ``Tracker.track``.

- :func:`klt_track`: OpenCV pyramidal Lucas-Kanade with VINS-Mono's settings (21x21 window,
  ``maxLevel=3``, i.e. pyramid levels 0..3 as VINS-Mono passes it), optionally with VINS-Mono's
  forward-backward check (a track is kept when tracking it back lands within 0.5 px).
- :func:`dense_flow_track`: a dense classical flow (OpenCV DIS, medium preset) sampled bilinearly
  at each feature and chained frame to frame, the stand-in for the paper's "RAFT-Sparse".
- :func:`coarse_track`: CoarseFlowNet alone (the paper's ablation R1): its 1/4-resolution flow
  sampled at each feature and chained frame to frame, no refiner, W = I.
- :func:`klt_lk_track`: KLT's frame-to-frame positions as the coarse stage, then the shipped
  tracker's joint Lucas-Kanade readout against X_{j-1} and X0: the shipped readout with no
  learned part and no CoarseFlowNet, the strongest classical peer of the shipped tracker.
- :class:`KltFrontEnd`: KLT online with VINS-Mono's refill (stable ids, new features each frame),
  the interface of ``Tracker.init/step``: what a VIO back end consumes.
"""

from __future__ import annotations

import cv2
import numpy as np

from kltnet_jax._track_result import TrackResult
from kltnet_jax.ops import in_border, to_gray


def _gray(frame: np.ndarray) -> np.ndarray:
    if frame.dtype != np.uint8:
        raise ValueError(f"frames must be uint8, got {frame.dtype}")
    if frame.ndim == 3:
        return to_gray(frame, "uint8")
    if frame.ndim == 2:
        return frame
    raise ValueError(f"each frame must be (H, W) or (H, W, 3), got {frame.shape}")


def _check(frames: np.ndarray, points0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    frames = np.asarray(frames)
    points0 = np.asarray(points0, dtype=np.float32)
    if frames.ndim not in (3, 4) or len(frames) < 1:
        raise ValueError(f"frames must be (T, H, W) or (T, H, W, 3), got {frames.shape}")
    if points0.ndim != 2 or points0.shape[1] != 2:
        raise ValueError(f"points0 must be (P, 2), got {points0.shape}")
    H, W = frames.shape[1:3]
    if (
        np.any(~np.isfinite(points0))
        or np.any(points0 < 0)
        or np.any(points0[:, 0] > W - 1)
        or np.any(points0[:, 1] > H - 1)
    ):
        raise ValueError("points0 must be finite and inside the first frame")
    return frames, points0


def _inside(p: np.ndarray, H: int, W: int, border: float) -> np.ndarray:
    # The tracker's rule (VINS-Mono's inBorder), so every front end keeps the same features.
    return np.asarray(in_border(np.asarray(p), H, W, border))


def klt_track(
    frames: np.ndarray,
    points0: np.ndarray,
    *,
    win_size: int = 21,
    max_level: int = 3,
    forward_backward: bool = False,
    fb_threshold: float = 0.5,
    border: float = 1.0,
) -> TrackResult:
    """Track ``points0 (P, 2)`` through ``frames (T, H, W[, 3]) uint8`` with pyramidal LK.

    A track is lost when LK reports failure, it leaves the image (``border`` px margin, as
    VINS-Mono's ``inBorder``), or, with ``forward_backward``, the backward track misses by more
    than ``fb_threshold`` px.  Lost tracks stay lost.
    """
    frames, points0 = _check(frames, points0)
    T, H, W = frames.shape[:3]
    P = len(points0)
    tracks = np.zeros((T, P, 2), np.float32)
    valid = np.zeros((T, P), bool)
    tracks[0], valid[0] = points0, True
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01)
    lk = dict(winSize=(win_size, win_size), maxLevel=max_level, criteria=criteria)
    prev = _gray(frames[0])
    for j in range(1, T):
        cur = _gray(frames[j])
        alive = valid[j - 1]
        tracks[j] = tracks[j - 1]
        if alive.any() and P:
            p0 = tracks[j - 1][alive].reshape(-1, 1, 2)
            p1, st, _ = cv2.calcOpticalFlowPyrLK(prev, cur, p0, None, **lk)
            ok = st.reshape(-1).astype(bool)
            p1 = p1.reshape(-1, 2)
            if forward_backward:
                pb, stb, _ = cv2.calcOpticalFlowPyrLK(cur, prev, p1.reshape(-1, 1, 2).copy(), None, **lk)
                ok &= stb.reshape(-1).astype(bool)
                ok &= np.linalg.norm(pb.reshape(-1, 2) - p0.reshape(-1, 2), axis=1) <= fb_threshold
            ok &= np.all(np.isfinite(p1), axis=1) & _inside(p1, H, W, border)
            idx = np.flatnonzero(alive)
            tracks[j, idx] = np.where(ok[:, None], p1, tracks[j - 1, idx])
            valid[j, idx] = ok
        prev = cur
    weights = np.broadcast_to(np.eye(2, dtype=np.float32), (T, P, 2, 2)).copy()
    return TrackResult(tracks=tracks, valid=valid, weights=weights)


def dense_flow_track(
    frames: np.ndarray, points0: np.ndarray, *, preset: int = cv2.DISOPTICAL_FLOW_PRESET_MEDIUM, border: float = 1.0
) -> TrackResult:
    """Chain OpenCV DIS dense flow, sampled bilinearly at each tracked point, frame to frame."""
    frames, points0 = _check(frames, points0)
    T, H, W = frames.shape[:3]
    P = len(points0)
    dis = cv2.DISOpticalFlow_create(preset)
    tracks = np.zeros((T, P, 2), np.float32)
    valid = np.zeros((T, P), bool)
    tracks[0], valid[0] = points0, True
    prev = _gray(frames[0])
    for j in range(1, T):
        cur = _gray(frames[j])
        flow = dis.calc(prev, cur, None)
        p = tracks[j - 1]
        # remap samples at pixel centres = integer coordinates, like the rest of the library.
        fx = cv2.remap(
            flow[..., 0],
            p[:, 0].reshape(1, -1),
            p[:, 1].reshape(1, -1),
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REPLICATE,
        )
        fy = cv2.remap(
            flow[..., 1],
            p[:, 0].reshape(1, -1),
            p[:, 1].reshape(1, -1),
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REPLICATE,
        )
        p1 = p + np.stack([fx.reshape(-1), fy.reshape(-1)], axis=1)
        ok = valid[j - 1] & _inside(p1, H, W, border)
        tracks[j] = np.where(ok[:, None], p1, p)
        valid[j] = ok
        prev = cur
    weights = np.broadcast_to(np.eye(2, dtype=np.float32), (T, P, 2, 2)).copy()
    return TrackResult(tracks=tracks, valid=valid, weights=weights)


def coarse_track(flow, frames: np.ndarray, points0: np.ndarray, *, border: float = 1.0) -> TrackResult:
    """Chain CoarseFlowNet's flow (a :class:`~kltnet_jax.pretrained.FlowPredictor`), sampled at
    each tracked point, frame to frame: ``p_j = p_{j-1} + f_coarse(p_{j-1})``, the first step of
    the KLTNet recurrence without the refinement.

    Frames are converted to grayscale as the tracker does (BT.601 luma in [0, 1]); the
    1/4-resolution flow (in 1/4-resolution pixels) is sampled and scaled to full-resolution pixels
    by :func:`kltnet_jax.models.sparse_flow`.  A track is lost when it leaves the image (``border``
    px margin); W = I.
    """
    from kltnet_jax.models import sparse_flow

    frames, points0 = _check(frames, points0)
    T, H, W = frames.shape[:3]
    P = len(points0)
    tracks = np.zeros((T, P, 2), np.float32)
    valid = np.zeros((T, P), bool)
    tracks[0], valid[0] = points0, True
    down = flow.model.config.downsample
    prev = to_gray(frames[0])
    for j in range(1, T):
        cur = to_gray(frames[j])
        p = tracks[j - 1]
        if P:
            f = np.asarray(sparse_flow(flow.pair_flow(prev, cur), p, scale=down))
            p1 = p + f
            ok = valid[j - 1] & np.all(np.isfinite(p1), axis=1) & _inside(p1, H, W, border)
            tracks[j] = np.where(ok[:, None], p1, p)
            valid[j] = ok
        prev = cur
    weights = np.broadcast_to(np.eye(2, dtype=np.float32), (T, P, 2, 2)).copy()
    return TrackResult(tracks=tracks, valid=valid, weights=weights)


def klt_lk_track(
    frames: np.ndarray,
    points0: np.ndarray,
    *,
    readout=None,
    win_size: int = 21,
    max_level: int = 3,
    border: float = 1.0,
) -> TrackResult:
    """Track ``points0 (P, 2)`` through ``frames (T, H, W[, 3]) uint8``: each frame, OpenCV's
    pyramidal LK moves every live track from its previous (refined) position, then the shipped
    readout aligns the patch there to X_{j-1} (the previous frame's patch at the previous
    position) and X0 (frame 0's patch at ``points0``) jointly, as the tracker's refiner does
    (``models.lk_readout`` from offset 0, border masks included).  ``readout``: a
    ``RefinerConfig`` holding the readout fields (default: the shipped tracker's).  A track is
    lost when KLT reports failure or it leaves the image (``border`` px, VINS-Mono's
    ``inBorder``); W = I."""
    import dataclasses

    import jax
    import jax.numpy as jnp

    from kltnet_jax.models import lk_readout
    from kltnet_jax.ops import extract_patches, patch_mask
    from kltnet_jax.pretrained import load_refiner, pretrained_refiner

    frames, points0 = _check(frames, points0)
    if readout is None:
        path, overrides = pretrained_refiner("refiner")
        readout = load_refiner(path, overrides)[0].config
    cfg = dataclasses.replace(readout, weights="none")
    if cfg.lk_iterations <= 0:
        raise ValueError("klt_lk_track needs an LK readout (lk_iterations > 0)")
    r = cfg.patch_size
    T, H, W = frames.shape[:3]
    P = len(points0)
    grays = [np.asarray(to_gray(f)) for f in frames]
    u8 = [_gray(f) for f in frames]
    slots = max(32, -(-P // 32) * 32)  # one compiled program per 32-slot bucket

    @jax.jit
    def polish(g_prev, g_cur, g0, p_prev, p_cur, p0):
        x_prev, _ = extract_patches(g_prev, p_prev, r)
        x_cur, _ = extract_patches(g_cur, p_cur, r)
        x0, _ = extract_patches(g0, p0, r)
        masks = tuple(patch_mask(c, H, W, r) for c in (p0, p_prev, p_cur))
        offset, _, _ = lk_readout(cfg, x0, x_prev, x_cur, jnp.zeros_like(p_cur), masks)
        return p_cur + offset

    def pad(a):
        return np.concatenate([a, np.repeat(a[:1], slots - len(a), axis=0)]) if len(a) < slots else a

    tracks = np.zeros((T, P, 2), np.float32)
    valid = np.zeros((T, P), bool)
    tracks[0], valid[0] = points0, True
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01)
    lk = dict(winSize=(win_size, win_size), maxLevel=max_level, criteria=criteria)
    g0 = jnp.asarray(grays[0])
    for j in range(1, T):
        alive = valid[j - 1]
        tracks[j] = tracks[j - 1]
        if not (alive.any() and P):
            continue
        idx = np.flatnonzero(alive)
        p_prev = tracks[j - 1][idx]
        p1, st, _ = cv2.calcOpticalFlowPyrLK(u8[j - 1], u8[j], p_prev.reshape(-1, 1, 2), None, **lk)
        p1 = p1.reshape(-1, 2)
        ok = st.reshape(-1).astype(bool) & np.all(np.isfinite(p1), axis=1)
        p1 = np.where(ok[:, None], p1, p_prev).astype(np.float32)
        n = len(idx)
        refined = np.asarray(
            polish(
                jnp.asarray(grays[j - 1]),
                jnp.asarray(grays[j]),
                g0,
                jnp.asarray(pad(p_prev)),
                jnp.asarray(pad(p1)),
                jnp.asarray(pad(points0[idx])),
            )
        )[:n]
        ok &= np.all(np.isfinite(refined), axis=1) & _inside(refined, H, W, border)
        tracks[j, idx] = np.where(ok[:, None], refined, tracks[j - 1, idx])
        valid[j, idx] = ok
    weights = np.broadcast_to(np.eye(2, dtype=np.float32), (T, P, 2, 2)).copy()
    return TrackResult(tracks, valid, weights)


class KltFrontEnd:
    """OpenCV KLT as VINS-Mono's front end runs it, online: track the live features into each new
    frame (pyramidal LK, optional forward-backward check), drop the lost ones, and refill to
    ``capacity`` with GFTT corners at least ``min_distance`` px from the survivors.

    The same interface as :class:`kltnet_jax.Tracker`'s online API: ``init(frame)`` and
    ``step(state, frame)`` return ``(state, TrackerOutput)`` with stable ids, ``W = I`` (KLT
    predicts no confidence) and ``new`` marking this frame's detections.
    """

    def __init__(
        self,
        capacity: int = 150,
        *,
        min_distance: int = 30,
        quality_level: float = 0.01,
        win_size: int = 21,
        max_level: int = 3,
        forward_backward: bool = True,
        fb_threshold: float = 0.5,
        border: float = 1.0,
    ):
        if capacity < 1 or min_distance < 1:
            raise ValueError(f"capacity and min_distance must be >= 1, got {capacity}, {min_distance}")
        self.capacity, self.min_distance, self.quality_level = capacity, min_distance, quality_level
        self.forward_backward, self.fb_threshold, self.border = forward_backward, fb_threshold, border
        self._lk = dict(
            winSize=(win_size, win_size),
            maxLevel=max_level,
            criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01),
        )

    def _output(self, positions, ids, new):
        from kltnet_jax.tracker import TrackerOutput

        n = len(positions)
        C = self.capacity
        out_ids = np.full(C, -1, np.int32)
        out_pos = np.zeros((C, 2), np.float32)
        out_ids[:n], out_pos[:n] = ids, positions
        valid = np.zeros(C, bool)
        valid[:n] = True
        is_new = np.zeros(C, bool)
        is_new[:n] = new
        W = np.broadcast_to(np.eye(2, dtype=np.float32), (C, 2, 2)).copy()
        return TrackerOutput(out_ids, out_pos, W, valid, is_new)

    def _refill(self, gray, positions, ids, next_id):
        from kltnet_jax.tracker import detect_features

        fresh = detect_features(
            gray,
            positions,
            self.capacity - len(positions),
            min_distance=self.min_distance,
            quality_level=self.quality_level,
            margin=int(np.ceil(self.border)),
        )
        new_ids = np.arange(next_id, next_id + len(fresh), dtype=np.int32)
        new = np.concatenate([np.zeros(len(positions), bool), np.ones(len(fresh), bool)])
        return (
            np.concatenate([positions, fresh]).astype(np.float32),
            np.concatenate([ids, new_ids]),
            new,
            next_id + len(fresh),
        )

    def init(self, frame: np.ndarray):
        gray = _gray(np.asarray(frame))
        positions, ids, new, next_id = self._refill(gray, np.zeros((0, 2), np.float32), np.zeros(0, np.int32), 0)
        return (gray, positions, ids, next_id), self._output(positions, ids, new)

    def step(self, state, frame: np.ndarray):
        prev, positions, ids, next_id = state
        cur = _gray(np.asarray(frame))
        H, W = cur.shape
        if len(positions):
            p0 = positions.reshape(-1, 1, 2)
            p1, st, _ = cv2.calcOpticalFlowPyrLK(prev, cur, p0, None, **self._lk)
            ok = st.reshape(-1).astype(bool)
            p1 = p1.reshape(-1, 2)
            if self.forward_backward:
                pb, stb, _ = cv2.calcOpticalFlowPyrLK(cur, prev, p1.reshape(-1, 1, 2).copy(), None, **self._lk)
                ok &= stb.reshape(-1).astype(bool)
                ok &= np.linalg.norm(pb.reshape(-1, 2) - positions, axis=1) <= self.fb_threshold
            ok &= np.all(np.isfinite(p1), axis=1) & _inside(p1, H, W, self.border)
            positions, ids = p1[ok].astype(np.float32), ids[ok]
        positions, ids, new, next_id = self._refill(cur, positions, ids, next_id)
        return (cur, positions, ids, next_id), self._output(positions, ids, new)
