"""Frame conversion shared by the tracker, training and evaluation."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

BT601 = (0.299, 0.587, 0.114)


def to_gray(frames):
    """``uint8 (..., H, W[, 3])`` RGB -> float32 ``(..., H, W)`` in [0, 1], BT.601 luma without
    rounding (what CoarseFlowNet and the refiner see in training and in the tracker).

    NumPy in gives NumPy out (host-side data pipelines); anything else gives a JAX array.
    """
    xp = np if isinstance(frames, np.ndarray) else jnp
    f = xp.asarray(frames).astype(xp.float32) / 255.0
    if f.ndim >= 3 and f.shape[-1] == 3:
        f = f @ xp.asarray(BT601, xp.float32)
    return f
