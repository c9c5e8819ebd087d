"""The coarse flow's supervision grid: full-resolution ground-truth flow to 1/``factor``."""

from __future__ import annotations

import numpy as np


def quarter_flow(flow: np.ndarray, valid: np.ndarray, factor: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Full-resolution GT flow ``(H, W, 2)`` + validity to the 1/``factor`` grid (block mean, in
    1/``factor``-resolution pixels); a block is valid only when every pixel in it is."""
    H, W = valid.shape
    h, w = H // factor, W // factor
    f = flow[: h * factor, : w * factor].reshape(h, factor, w, factor, 2)
    v = valid[: h * factor, : w * factor].reshape(h, factor, w, factor)
    ok = np.asarray(v.all(axis=(1, 3)))
    q = np.where(ok[..., None], f.mean(axis=(1, 3)) / factor, 0.0).astype(np.float32)
    return q, ok
