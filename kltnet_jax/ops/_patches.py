"""Square image patches at sub-pixel positions (pure jnp).

Pixel coordinates are ``(x, y)`` = (column, row) with pixel centres at integer values, so
``(0, 0)`` is the centre of the top-left pixel (OpenCV's convention).  A patch of odd ``size``
"centred at p" samples ``p + {-(size-1)/2 .. (size-1)/2}^2``; row ``i``, column ``j`` of the patch is
the image at ``(p_x - h + j, p_y - h + i)`` with ``h = (size - 1) / 2``, exactly what
``cv2.getRectSubPix(image, (size, size), p)`` returns.
"""

from __future__ import annotations

import functools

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
@functools.partial(jax.jit, static_argnames="size")
def extract_patches(
    image: Float[Array, "H W"],
    centres: Float[Array, "P 2"],
    size: int = 31,
) -> tuple[Float[Array, "P r r"], Bool[Array, "P"]]:
    """Bilinear ``size x size`` patches of ``image`` centred at sub-pixel ``centres`` (x, y).

    Samples outside the image replicate the border (``cv2.getRectSubPix``'s behaviour), so every
    patch is defined and differentiable in its centre; ``valid`` is False where any sample of the
    patch lies outside ``[0, W-1] x [0, H-1]`` (or the centre is not finite), which is where the
    replicated border makes the patch untrustworthy.

    One gather of ``4 * P * size^2`` taps: 150 patches of 31x31 cost well under a millisecond on CPU.
    """
    if image.ndim != 2:
        raise ValueError(f"extract_patches: image must be (H, W) grayscale, got shape {image.shape}")
    if centres.ndim != 2 or centres.shape[-1] != 2:
        raise ValueError(f"extract_patches: centres must be (P, 2), got shape {centres.shape}")
    offsets = patch_offsets(size, centres.dtype)
    points = centres[:, None, None, :] + offsets[None]
    patches, _ = bilinear_sample(image, points, mode="edge")
    return patches, patch_inside(centres, *image.shape, size)


def patch_inside(centres: Float[Array, "*P 2"], height: int, width: int, size: int = 31) -> Bool[Array, "*P"]:
    """Whether the ``size x size`` patch around each centre lies inside ``[0, W-1] x [0, H-1]``
    (``extract_patches``'s ``valid``, without cutting the patch)."""
    # Validity of the whole patch follows from its two extreme corners; cheaper than reducing
    # the per-sample mask and also False for NaN centres (every comparison with NaN is False).
    h = (size - 1) / 2
    x, y = centres[..., 0], centres[..., 1]
    return (x - h >= 0) & (x + h <= width - 1) & (y - h >= 0) & (y + h <= height - 1)
