"""Texture pools (scikit-image photographs and procedural patterns) and mipmapped texture atlases.

The train and eval pools use disjoint photographs; procedural textures are drawn fresh from each
sequence's generator, so no texture image is shared between a training and an evaluation sequence.
Only images that ship inside scikit-image are used (no pooch download).
"""

from __future__ import annotations

import dataclasses
import functools

import cv2
import numpy as np

TRAIN_PHOTOS: tuple[str, ...] = (
    "astronaut",
    "coffee",
    "brick",
    "grass",
    "rocket",
    "coins",
    "page",
    "hubble_deep_field",
    "cell",
    "colorwheel",
    "clock",
)
EVAL_PHOTOS: tuple[str, ...] = (
    "camera",
    "chelsea",
    "gravel",
    "moon",
    "text",
    "immunohistochemistry",
    "retina",
)
PROCEDURAL: tuple[str, ...] = ("noise", "checker", "stripes", "blobs")


@functools.cache
def _photo(name: str) -> np.ndarray:
    import skimage.data

    img = np.asarray(getattr(skimage.data, name)())
    if img.dtype == bool:
        img = img.astype(np.uint8) * 255
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=-1)
    return np.ascontiguousarray(img[..., :3].astype(np.uint8))


PROBE_PHOTOS: tuple[str, ...] = ("astronaut", "coffee", "rocket")
"""The photographs the precision probes shift (``kltnet_jax.eval.probes``): in the original
'train' pool, which the shipped weights were trained on, and left out of 'train_real'."""


def photo_names(split: str) -> tuple[str, ...]:
    """The photographs of the 'train', 'eval' or 'train_real' pool ('train' without the probes'
    photographs; none of them is an evaluation photograph or the Middlebury motorcycle)."""
    if split == "train":
        return TRAIN_PHOTOS
    if split == "eval":
        return EVAL_PHOTOS
    if split == "train_real":
        return tuple(p for p in TRAIN_PHOTOS if p not in PROBE_PHOTOS)
    raise ValueError(f"texture split must be 'train', 'eval' or 'train_real', got {split!r}")


def photo_texture(name: str, size: int, rng: np.random.Generator) -> np.ndarray:
    """A random square crop of a photograph, flipped/rotated, contrast-jittered: ``(size, size, 3)`` uint8."""
    img = _photo(name)
    h, w = img.shape[:2]
    side = int(min(h, w) * rng.uniform(0.5, 1.0))
    y0 = int(rng.integers(0, h - side + 1))
    x0 = int(rng.integers(0, w - side + 1))
    crop = img[y0 : y0 + side, x0 : x0 + side]
    crop = np.rot90(crop, int(rng.integers(4)))
    if rng.random() < 0.5:
        crop = crop[:, ::-1]
    crop = cv2.resize(np.ascontiguousarray(crop), (size, size), interpolation=cv2.INTER_AREA)
    f = crop.astype(np.float32)
    f = (f - f.mean()) * rng.uniform(0.7, 1.3) + f.mean() * rng.uniform(0.8, 1.2)
    f = f * rng.uniform(0.85, 1.15, size=3)  # mild tint so grey photographs are not all alike
    return np.clip(f + 0.5, 0, 255).astype(np.uint8)


def _smooth_noise(size: int, rng: np.random.Generator, octaves: int = 5) -> np.ndarray:
    """Multi-octave value noise in [0, 1], ``(size, size)``."""
    acc = np.zeros((size, size), np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        cells = 2 ** (o + 2)
        grid = rng.random((cells, cells)).astype(np.float32)
        acc += amp * cv2.resize(grid, (size, size), interpolation=cv2.INTER_CUBIC)
        total += amp
        amp *= 0.6
    acc /= total
    return (acc - acc.min()) / max(float(np.ptp(acc)), 1e-6)


def procedural_texture(kind: str, size: int, rng: np.random.Generator) -> np.ndarray:
    """A procedural pattern ('noise', 'checker', 'stripes', 'blobs'): ``(size, size, 3)`` uint8."""
    c0, c1 = rng.uniform(0, 255, size=3), rng.uniform(0, 255, size=3)
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / size
    if kind == "noise":
        m = _smooth_noise(size, rng)
    elif kind == "checker":
        n = int(rng.integers(3, 12))
        a = rng.uniform(0, np.pi)
        u, v = np.cos(a) * xx + np.sin(a) * yy, -np.sin(a) * xx + np.cos(a) * yy
        m = ((np.floor(u * n) + np.floor(v * n)) % 2).astype(np.float32)
        m = cv2.GaussianBlur(m, (0, 0), 0.7)  # a little softness keeps the pattern band-limited
    elif kind == "stripes":
        n = rng.uniform(3, 20)
        a = rng.uniform(0, np.pi)
        m = 0.5 + 0.5 * np.sin(2 * np.pi * n * (np.cos(a) * xx + np.sin(a) * yy))
        m = m * (0.7 + 0.3 * _smooth_noise(size, rng, 3))
    elif kind == "blobs":
        m = np.zeros((size, size), np.float32)
        for _ in range(int(rng.integers(15, 60))):
            cx, cy, r = rng.random() * size, rng.random() * size, rng.uniform(0.02, 0.12) * size
            cv2.circle(m, (int(cx), int(cy)), int(r), float(rng.uniform(0.3, 1.0)), -1, cv2.LINE_AA)
        m = np.clip(m + 0.15 * _smooth_noise(size, rng, 4), 0, 1)
    else:
        raise ValueError(f"unknown procedural texture {kind!r}; choose from {PROCEDURAL}")
    img = c0 + m[..., None] * (c1 - c0)
    return np.clip(img + 0.5, 0, 255).astype(np.uint8)


def flat_texture(size: int, rng: np.random.Generator, noise: float) -> np.ndarray:
    """A near-uniform wall: one colour plus faint smooth noise of ``noise`` grey levels."""
    base = rng.uniform(90, 200) * rng.uniform(0.9, 1.1, size=3)
    m = _smooth_noise(size, rng, 4) - 0.5
    return np.clip(base + 2 * noise * m[..., None] + 0.5, 0, 255).astype(np.uint8)


@dataclasses.dataclass(frozen=True)
class Atlas:
    """All mip levels of ``slots`` square textures, packed as one flat RGBA uint32 table.

    Texel ``(x, y)`` of slot ``k`` at level ``l`` lives at
    ``offsets[l] + k * sizes[l]**2 + y * sizes[l] + x``; level 0 is ``size x size``.
    """

    table: np.ndarray
    """``(N,)`` uint32, R | G << 8 | B << 16."""
    offsets: np.ndarray
    """``(levels,)`` int32 start of each level."""
    size: int
    """Side of level 0."""
    slots: int
    """Textures held."""

    @property
    def levels(self) -> int:
        return len(self.offsets)


def build_atlas(textures: list[np.ndarray], size: int) -> Atlas:
    """Pack ``(size, size, 3)`` uint8 textures and their box-filtered mip pyramids into an Atlas."""
    if size & (size - 1):
        raise ValueError(f"texture size must be a power of two, got {size}")
    for t in textures:
        if t.shape != (size, size, 3) or t.dtype != np.uint8:
            raise ValueError(f"textures must be ({size}, {size}, 3) uint8, got {t.shape} {t.dtype}")
    level = np.stack(textures).astype(np.float32)
    chunks, offsets, off = [], [], 0
    while True:
        q = np.clip(np.rint(level), 0, 255).astype(np.uint32)
        packed = q[..., 0] | (q[..., 1] << 8) | (q[..., 2] << 16)
        chunks.append(packed.reshape(-1))
        offsets.append(off)
        off += packed.size
        s = level.shape[1]
        if s == 1:
            break
        # Box filtering of the float level keeps every coarser level the exact mean of its children.
        level = level.reshape(len(textures), s // 2, 2, s // 2, 2, 3).mean(axis=(2, 4))
    return Atlas(np.concatenate(chunks), np.asarray(offsets, np.int32), size, len(textures))
