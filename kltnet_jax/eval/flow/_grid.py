"""Flow between the full-resolution grid and a 1/``scale`` grid (NumPy).

A flow on the 1/``scale`` grid is in 1/``scale``-resolution pixels; full-resolution flow in
full-resolution pixels.  Pixel centres at integer ``(x, y)``: full-resolution pixel ``x`` sits at
``(x + 0.5) / scale - 0.5`` on the coarse grid.  ``scale`` is the model's
``CoarseFlowConfig.downsample`` (4) at every call site.
"""

from __future__ import annotations

import cv2
import numpy as np
from jaxtyping import Bool, Float


def upsample_flow(
    flow_coarse: Float[np.ndarray, "h w 2"], shape: tuple[int, int], scale: int
) -> Float[np.ndarray, "H W 2"]:
    """1/``scale`` flow in 1/``scale`` pixels -> full-resolution ``shape`` in full-resolution pixels.

    cv2.resize's bilinear mode maps output pixel ``x`` to input ``(x + 0.5) / scale - 0.5`` and
    replicates the border: the pixel-centre convention of :func:`kltnet_jax.models.sparse_flow`.
    The grid may be larger than ``shape`` (frames padded at the bottom/right); it is cropped.
    """
    h, w = flow_coarse.shape[:2]
    up = cv2.resize(np.asarray(flow_coarse, np.float32), (w * scale, h * scale), interpolation=cv2.INTER_LINEAR)
    return up[: shape[0], : shape[1]] * scale


def block_flow(
    flow: Float[np.ndarray, "H W 2"], valid: Bool[np.ndarray, "H W"], scale: int
) -> tuple[Float[np.ndarray, "h w 2"], Bool[np.ndarray, "h w"]]:
    """Full-resolution flow to the 1/``scale`` grid as in training (block means in 1/``scale``
    pixels over the ``floor(H / scale) x floor(W / scale)`` whole blocks; a block is valid only
    when all its pixels are)."""
    from kltnet_jax.models import quarter_flow

    return quarter_flow(flow, valid, scale)


def quarter_floor_flow(
    flow: Float[np.ndarray, "H W 2"], valid: Bool[np.ndarray, "H W"], scale: int
) -> Float[np.ndarray, "h w 2"]:
    """A 1/``scale`` grid for ``flow`` (in 1/``scale`` pixels): each block's mean over its valid
    pixels; blocks with none take the value of the nearest block that has some (the
    upsampler interpolates across them, so they must not be left at 0).  The grid covers
    ``ceil(H / scale) x ceil(W / scale)`` blocks, as a frame padded to a multiple of ``scale``."""
    from scipy import ndimage

    H, W = valid.shape
    h, w = -(-H // scale), -(-W // scale)
    f = np.zeros((h * scale, w * scale, 2), np.float64)
    v = np.zeros((h * scale, w * scale), np.float64)
    ok = valid & np.all(np.isfinite(flow), axis=-1)
    f[:H, :W] = np.where(ok[..., None], flow, 0.0)
    v[:H, :W] = ok
    sums = f.reshape(h, scale, w, scale, 2).sum(axis=(1, 3))
    counts = v.reshape(h, scale, w, scale).sum(axis=(1, 3))
    q = sums / np.maximum(counts, 1)[..., None] / scale
    empty = counts == 0
    if empty.all():
        return np.zeros((h, w, 2), np.float32)
    if empty.any():
        _, (iy, ix) = ndimage.distance_transform_edt(empty, return_indices=True)
        q = q[iy, ix]
    return q.astype(np.float32)
