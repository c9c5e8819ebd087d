"""Bilinear sampling at sub-pixel positions (pure jnp).

Pixel coordinates are ``(x, y)`` = (column, row) with pixel centres at integer values, so
``(0, 0)`` is the centre of the top-left pixel (OpenCV's convention).
"""

from __future__ import annotations

from typing import Literal

import jax.numpy as jnp
from jaxtyping import Array, Bool, Float


def bilinear_sample(
    image: Float[Array, "H W *C"],
    points: Float[Array, "*batch 2"],
    *,
    mode: Literal["zero", "edge"] = "zero",
) -> tuple[Float[Array, "*batch *C"], Bool[Array, "*batch"]]:
    """Sample ``image`` bilinearly at ``points`` (x, y).

    ``mode="zero"`` treats pixels outside the image as zero (RAFT's correlation lookup);
    ``mode="edge"`` replicates the border (``cv2.getRectSubPix``).  The second output is True where
    the point lies inside ``[0, W-1] x [0, H-1]`` (all four taps inside the image).
    """
    H, W = image.shape[0], image.shape[1]
    x, y = points[..., 0], points[..., 1]
    x0f, y0f = jnp.floor(x), jnp.floor(y)
    wx, wy = x - x0f, y - y0f
    x0, y0 = x0f.astype(jnp.int32), y0f.astype(jnp.int32)
    x1, y1 = x0 + 1, y0 + 1

    def tap(xi, yi):
        inside = (xi >= 0) & (xi < W) & (yi >= 0) & (yi < H)
        v = image[jnp.clip(yi, 0, H - 1), jnp.clip(xi, 0, W - 1)]
        if mode == "zero":
            v = jnp.where(inside.reshape(inside.shape + (1,) * (v.ndim - inside.ndim)), v, 0)
        return v

    extra = (1,) * (image.ndim - 2)
    wx_, wy_ = wx.reshape(wx.shape + extra), wy.reshape(wy.shape + extra)
    out = (
        tap(x0, y0) * (1 - wx_) * (1 - wy_)
        + tap(x1, y0) * wx_ * (1 - wy_)
        + tap(x0, y1) * (1 - wx_) * wy_
        + tap(x1, y1) * wx_ * wy_
    )
    valid = (x >= 0) & (x <= W - 1) & (y >= 0) & (y <= H - 1)
    return out, valid
