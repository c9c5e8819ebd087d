"""Frame conversion shared by the tracker, training and evaluation."""

from __future__ import annotations

from typing import Literal

import cv2
import jax.numpy as jnp
import numpy as np

BT601 = (0.299, 0.587, 0.114)

# BT.601 in 15-bit fixed point, blue adjusted so that the weights sum to 2**15 (white stays 255):
# (9798, 19235, 3735), the integer weights of OpenCV's uint8 RGB2GRAY, which the uint8 path of
# `to_gray` reproduces bit for bit (round half up).
_Q = 15
_BT601_FIXED = (round(BT601[0] * 2**_Q), round(BT601[1] * 2**_Q))
_BT601_FIXED = (*_BT601_FIXED, 2**_Q - sum(_BT601_FIXED))


def to_gray(frames, dtype: Literal["float32", "uint8"] = "float32"):
    """``uint8 (..., H, W[, 3])`` RGB -> ``(..., H, W)`` BT.601 luma.

    ``dtype="float32"``: in [0, 1] without rounding (what CoarseFlowNet and the refiner see in
    training and in the tracker).  ``dtype="uint8"``: rounded to uint8 in 15-bit fixed point,
    identical to ``cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY)`` (what the OpenCV baselines and the
    GFTT detector take).  Input that is already grayscale ``(..., H, W)`` is only converted to
    ``dtype`` (scaled to [0, 1] for float32).

    NumPy in gives NumPy out (host-side data pipelines); anything else gives a JAX array.
    """
    xp = np if isinstance(frames, np.ndarray) else jnp
    f = xp.asarray(frames)
    rgb = f.ndim >= 3 and f.shape[-1] == 3
    if dtype == "uint8":
        if rgb and xp is np and f.ndim == 3 and f.dtype == np.uint8:
            return cv2.cvtColor(f, cv2.COLOR_RGB2GRAY)  # the same values, ~10x faster than the matmul
        if rgb:
            f = (f.astype(xp.int32) @ xp.asarray(_BT601_FIXED, xp.int32) + 2 ** (_Q - 1)) >> _Q
        return f.astype(xp.uint8)
    if dtype != "float32":
        raise ValueError(f"dtype must be 'float32' or 'uint8', got {dtype!r}")
    f = f.astype(xp.float32) / 255.0
    if rgb:
        f = f @ xp.asarray(BT601, xp.float32)
    return f
