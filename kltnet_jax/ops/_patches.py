"""Square image patches at sub-pixel positions (pure jnp).

Pixel coordinates are ``(x, y)`` = (column, row) with pixel centres at integer values, so
``(0, 0)`` is the centre of the top-left pixel (OpenCV's convention).  A patch of odd ``size``
"centred at p" samples ``p + {-(size-1)/2 .. (size-1)/2}^2``; row ``i``, column ``j`` of the patch is
the image at ``(p_x - h + j, p_y - h + i)`` with ``h = (size - 1) / 2``, exactly what
``cv2.getRectSubPix(image, (size, size), p)`` returns.
"""

from __future__ import annotations

import functools
from typing import Literal

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from ._sampling import bilinear_sample


def patch_offsets(size: int = 31, dtype=jnp.float32) -> Float[Array, "r r 2"]:
    """The ``(x, y)`` offsets of a patch's samples from its centre, row-major (row = y)."""
    if size < 1 or size % 2 == 0:
        raise ValueError(f"patch size must be a positive odd integer, got {size}")
    h = (size - 1) // 2
    r = jnp.arange(-h, h + 1, dtype=dtype)
    dy, dx = jnp.meshgrid(r, r, indexing="ij")
    return jnp.stack([dx, dy], axis=-1)


# Jitted here because eager dispatch of the gather's dozen small ops costs seconds on CPU;
# inside a caller's jit this is inlined as usual.
@functools.partial(jax.jit, static_argnames=("size", "method"))
def extract_patches(
    image: Float[Array, "H W"],
    centres: Float[Array, "P 2"],
    size: int = 31,
    method: Literal["auto", "block", "taps"] = "auto",
) -> tuple[Float[Array, "P r r"], Bool[Array, " P"]]:
    """Bilinear ``size x size`` patches of ``image`` centred at sub-pixel ``centres`` (x, y).

    Samples outside the image replicate the border (``cv2.getRectSubPix``'s behaviour), so every
    patch is defined and differentiable in its centre; ``valid`` is False where any sample of the
    patch lies outside ``[0, W-1] x [0, H-1]`` (or the centre is not finite), which is where the
    replicated border makes the patch untrustworthy.

    Two computations of the same values (to float32 rounding), chosen by ``method``:

    - ``"taps"``: one gather of the ``4 * size^2`` bilinear taps of every patch;
    - ``"block"``: every sample of a patch shares its centre's sub-pixel fraction, so a patch is
      one contiguous ``(size + 1)^2`` block of the edge-padded image and a blend of four shifted
      slices of it (as ``shifted_window`` does inside a patch); it pays for padding the image once.
    - ``"auto"`` (default): ``"block"`` when the taps outnumber the padded image's pixels.
      Measured on XLA:CPU at 640x480: 150 patches of 31x31 take 0.33-0.35 ms as blocks vs
      0.59-0.61 ms as taps; 32 patches per image 0.39-0.46 vs 0.26 ms (the pad dominates).
    """
    if image.ndim != 2:
        raise ValueError(f"extract_patches: image must be (H, W) grayscale, got shape {image.shape}")
    if centres.ndim != 2 or centres.shape[-1] != 2:
        raise ValueError(f"extract_patches: centres must be (P, 2), got shape {centres.shape}")
    if method not in ("auto", "block", "taps"):
        raise ValueError(f"extract_patches: method must be 'auto', 'block' or 'taps', got {method!r}")
    offsets = patch_offsets(size, centres.dtype)
    H, W = image.shape
    valid = patch_inside(centres, H, W, size)
    # Edge padding by m = size + 1 (see _block_patches).
    m = size + 1
    if method == "auto":
        method = "block" if 4 * centres.shape[0] * size * size >= (H + 2 * m) * (W + 2 * m) else "taps"
    if method == "taps":
        patches, _ = bilinear_sample(image, centres[:, None, None, :] + offsets[None], mode="edge")
        return patches, valid
    return _block_patches(image, centres, size, m), valid


def _block_patches(
    image: Float[Array, "H W"], centres: Float[Array, "P 2"], size: int, m: int
) -> Float[Array, "P r r"]:
    # Padding by m = size + 1 makes every sample in [-m, W-1+m] read what clamping to the image
    # would; a centre beyond h + 1 px outside the image has every sample clamped to the same
    # border row/column, so clamping the centre there first changes nothing.
    H, W = image.shape
    h = (size - 1) // 2
    padded = jnp.pad(image, m, mode="edge")
    cx = jnp.clip(centres[:, 0], -h - 1, W + h)
    cy = jnp.clip(centres[:, 1], -h - 1, H + h)
    x0, y0 = jnp.floor(cx), jnp.floor(cy)
    fx, fy = (cx - x0)[:, None, None], (cy - y0)[:, None, None]
    sx = x0.astype(jnp.int32) - h + m
    sy = y0.astype(jnp.int32) - h + m
    block = jax.vmap(lambda a, b: jax.lax.dynamic_slice(padded, (a, b), (size + 1, size + 1)))(sy, sx)
    top = block[:, :-1, :-1] * (1 - fx) + block[:, :-1, 1:] * fx
    bottom = block[:, 1:, :-1] * (1 - fx) + block[:, 1:, 1:] * fx
    return top * (1 - fy) + bottom * fy


def patch_inside(centres: Float[Array, "*P 2"], height: int, width: int, size: int = 31) -> Bool[Array, "*P"]:
    """Whether the ``size x size`` patch around each centre lies inside ``[0, W-1] x [0, H-1]``
    (``extract_patches``'s ``valid``, without cutting the patch)."""
    # Validity of the whole patch follows from its two extreme corners; cheaper than reducing
    # the per-sample mask and also False for NaN centres (every comparison with NaN is False).
    h = (size - 1) / 2
    x, y = centres[..., 0], centres[..., 1]
    return (x - h >= 0) & (x + h <= width - 1) & (y - h >= 0) & (y + h <= height - 1)


BORDER_PX = 1
"""How far inside the image a feature must stay (VINS-Mono's ``BORDER_SIZE``)."""


def in_border(centres: Float[Array, "*P 2"], height: int, width: int, border: int = BORDER_PX) -> Bool[Array, "*P"]:
    """VINS-Mono's ``inBorder``: the pixel nearest each centre is at least ``border`` px inside the
    image, ``border <= round(x) <= W - 1 - border`` (and the same for y); False for NaN.

    Written as ``x >= border - 1/2`` and ``x < W - border - 1/2`` (rounding half up), so that it
    is one comparison for NumPy and JAX arrays alike.  A track is kept and a feature detected
    under this rule: the patches around it read the replicated border (:func:`extract_patches`)
    and :func:`patch_mask` says which of their samples are real.
    """
    x, y = centres[..., 0], centres[..., 1]
    lo = border - 0.5
    return (x >= lo) & (x < width - 1 - lo) & (y >= lo) & (y < height - 1 - lo)


def patch_mask(centres: Float[Array, "P 2"], height: int, width: int, size: int = 31) -> Float[Array, "P r r"]:
    """1.0 where a sample of :func:`extract_patches`' patch around each centre lies inside
    ``[0, W-1] x [0, H-1]`` (a real pixel, or a blend of real ones), 0.0 where it reads the
    replicated border; all zeros for a NaN centre."""
    offsets = patch_offsets(size, centres.dtype)
    s = centres[:, None, None, :] + offsets[None]
    inside = (s[..., 0] >= 0) & (s[..., 0] <= width - 1) & (s[..., 1] >= 0) & (s[..., 1] <= height - 1)
    return inside.astype(centres.dtype)
