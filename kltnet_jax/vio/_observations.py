"""From a tracker's output arrays to the back end's per-frame observations.

A tracker returns ``tracks (T, P, 2)`` pixels, ``valid (T, P)`` and ``weights (T, P, 2, 2)``
(``kltnet_jax.TrackResult``).  KLTNet's weights are dimensionless and relative: divided by the
training-set median scale, so a median observation has ``W ~ I``.  The back end needs an
information matrix in pixel units, so one number fixes the scale:

    W_px = W / sigma_px^2,

``sigma_px`` being the pixel standard deviation of a median observation (default 1.5 px, the
value VINS-Mono assumes for KLT).  KLT predicts no weights: it gets ``W = I``, i.e.
``W_px = I / sigma_px^2``.  KLTNet learns its weights for residuals in normalised coordinates; with
square pixels and zero skew (``fx = fy``) a normalised residual is the pixel residual divided by
``f``, so the direction of ``W`` carries over to pixels unchanged and only the (relative) scale is
set here.  For ``fx != fy`` the anisotropy is not re-expressed.
"""

from __future__ import annotations

import numpy as np

from ._types import FrameObservations, check_spd_2x2

DEFAULT_SIGMA_PX = 1.5


def pixel_information(W: np.ndarray | None, shape: tuple[int, ...], sigma_px: float = DEFAULT_SIGMA_PX) -> np.ndarray:
    """``W_px = W / sigma_px^2`` ``(*shape, 2, 2)``; ``W = None`` (a tracker without weights) is ``I``."""
    sigma_px = float(sigma_px)
    if not np.isfinite(sigma_px) or sigma_px <= 0:
        raise ValueError(f"sigma_px must be finite and > 0, got {sigma_px!r}")
    if W is None:
        return np.broadcast_to(np.eye(2) / sigma_px**2, tuple(shape) + (2, 2)).copy()
    W = np.asarray(W, dtype=np.float64)
    if W.shape != tuple(shape) + (2, 2):
        raise ValueError(f"weights must have shape {tuple(shape) + (2, 2)}, got {W.shape}")
    return W / sigma_px**2


def segment_track_ids(valid: np.ndarray) -> np.ndarray:
    """Track ids ``(T, P)`` int64 for slot-indexed tracks: a new id whenever a slot turns valid.

    A slot that is lost and later valid again (a re-seeded slot) starts a new track, so the back
    end never ties two different scene points to one landmark.  Ids count up in the order the
    segments start (frame-major, then slot); entries where ``valid`` is False are ``-1``.
    """
    valid = np.asarray(valid, bool)
    T, P = valid.shape
    prev = np.zeros(P, bool)
    current = np.full(P, -1, np.int64)
    ids = np.full((T, P), -1, np.int64)
    next_id = 0
    for t in range(T):
        starts = valid[t] & ~prev
        n = int(starts.sum())
        current[starts] = next_id + np.arange(n)
        next_id += n
        ids[t] = np.where(valid[t], current, -1)
        prev = valid[t]
    return ids


def observations_from_tracks(
    t_s: np.ndarray,
    tracks: np.ndarray,
    valid: np.ndarray,
    weights: np.ndarray | None = None,
    *,
    sigma_px: float = DEFAULT_SIGMA_PX,
    track_ids: np.ndarray | None = None,
) -> list[FrameObservations]:
    """One :class:`FrameObservations` per frame from a tracker's arrays.

    - ``t_s (T,)``: frame timestamps, seconds.
    - ``tracks (T, P, 2)``: undistorted pixel positions ``(x, y)``, pixel centres at integers.
    - ``valid (T, P)``: which entries are observations.
    - ``weights (T, P, 2, 2)``: the tracker's relative weights (median ~ I), or ``None`` for a
      tracker without weights (KLT: ``W = I``).
    - ``sigma_px``: pixel standard deviation of a median observation; ``W_px = W / sigma_px^2``.
    - ``track_ids (T, P)``: ids of the online tracker; default :func:`segment_track_ids`.

    Raises ValueError for shape mismatches and for a valid weight that is not symmetric positive
    definite (naming the frame and slot).
    """
    t_s = np.asarray(t_s, np.float64)
    tracks = np.asarray(tracks, np.float64)
    valid = np.asarray(valid, bool)
    if tracks.ndim != 3 or tracks.shape[-1] != 2:
        raise ValueError(f"tracks must have shape (T, P, 2), got {tracks.shape}")
    T, P = tracks.shape[:2]
    if valid.shape != (T, P):
        raise ValueError(f"valid must have shape {(T, P)}, got {valid.shape}")
    if t_s.shape != (T,):
        raise ValueError(f"t_s must have shape ({T},), got {t_s.shape}")
    W_px = pixel_information(weights, (T, P), sigma_px)
    if track_ids is None:
        track_ids = segment_track_ids(valid)
    track_ids = np.asarray(track_ids)
    if track_ids.shape != (T, P):
        raise ValueError(f"track_ids must have shape {(T, P)}, got {track_ids.shape}")
    out = []
    for t in range(T):
        keep = valid[t] & np.all(np.isfinite(tracks[t]), axis=-1)
        bad = check_spd_2x2("weights", W_px[t][keep])
        if bad.size:
            slot = int(np.flatnonzero(keep)[bad[0]])
            raise ValueError(f"weights[{t}, {slot}] is not symmetric positive definite: {W_px[t, slot].tolist()}")
        out.append(FrameObservations(float(t_s[t]), track_ids[t][keep], tracks[t][keep], W_px[t][keep]))
    return out
