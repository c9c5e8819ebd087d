"""When a frame becomes a keyframe."""

from __future__ import annotations

import numpy as np

from ._config import VioConfig
from ._types import FrameObservations


def is_keyframe(
    frame: int,
    last_kf_frame: int,
    obs: FrameObservations,
    kf_obs: FrameObservations,
    R_cam_kfcam: np.ndarray,
    K: np.ndarray,
    config: VioConfig,
) -> bool:
    """Whether ``frame`` (observations ``obs``) becomes a keyframe after ``last_kf_frame``
    (observations ``kf_obs``), by the rules of :class:`VioConfig`.

    The parallax is rotation-compensated: each shared track's keyframe pixel is moved by the
    camera rotation since the keyframe, ``R_cam_kfcam (3, 3)`` (maps keyframe-camera directions
    into the current camera; from the gyro), before its displacement is measured, because a
    rotation alone adds no baseline to triangulate with.  ``K (3, 3)``: pinhole intrinsics.
    """
    if frame - last_kf_frame >= config.keyframe_every:
        return True
    _, a, b = np.intersect1d(obs.track_ids, kf_obs.track_ids, assume_unique=True, return_indices=True)
    if a.size < config.keyframe_min_shared_tracks:
        return True
    if not np.isfinite(config.keyframe_parallax_px):
        return False
    h = np.concatenate([kf_obs.uv[b], np.ones((b.size, 1))], axis=-1) @ np.linalg.inv(K).T
    r = h @ (K @ R_cam_kfcam).T
    with np.errstate(divide="ignore", invalid="ignore"):
        derotated = r[:, :2] / r[:, 2:3]
    d = np.linalg.norm(obs.uv[a] - derotated, axis=-1)
    d = d[np.isfinite(d)]
    return bool(d.size and np.mean(d) >= config.keyframe_parallax_px)
