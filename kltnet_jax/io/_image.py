"""Image files as the tracker takes them: ``uint8``, grey ``(H, W)`` or RGB ``(H, W, 3)``."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np


def scale_to_uint8(pixels: np.ndarray, name: str = "image") -> np.ndarray:
    """``uint8`` pixels as they are, ``uint16`` ones scaled to 8 bits as ``round(v / 257)``
    (65535 -> 255); any other dtype raises ValueError naming ``name``.  Any shape."""
    a = np.asarray(pixels)
    if a.dtype == np.uint16:
        return np.round(a / 257.0).astype(np.uint8)
    if a.dtype != np.uint8:
        raise ValueError(f"{name}: {a.dtype} pixels are not supported (uint8, or uint16 scaled to 8 bits)")
    return a


def as_uint8(image: np.ndarray, name: str = "image") -> np.ndarray:
    """``image`` as the tracker's ``uint8`` grey ``(H, W)`` or RGB ``(H, W, 3)``.

    - ``uint8`` passes; ``uint16`` (TUM-VI's 16-bit exports, machine-vision cameras) is scaled
      to 8 bits as ``round(v / 257)`` (65535 -> 255).
    - ``(H, W, 1)`` becomes ``(H, W)``; a fourth (alpha) channel is dropped; grey + alpha keeps
      the grey.  Channels are taken as given (RGB): :func:`read_image` converts OpenCV's BGR.
    - Anything else (float images, signed integers, other channel counts) raises ValueError
      naming ``name``.
    """
    a = scale_to_uint8(image, name)
    if a.ndim == 3 and a.shape[2] in (1, 2):
        a = a[..., 0]
    elif a.ndim == 3 and a.shape[2] == 4:
        a = a[..., :3]
    if a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] != 3):
        raise ValueError(f"{name}: shape {a.shape} is not an (H, W) grey or (H, W, 3) colour image")
    return np.ascontiguousarray(a)


def read_image(path: str | Path) -> np.ndarray:
    """An image file as :func:`as_uint8` returns it (RGB for colour files); a one-line
    ValueError naming the file if it cannot be read or its format is not supported."""
    path = Path(path)
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"cannot read image {path}")
    if img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    elif img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    return as_uint8(img, str(path))
