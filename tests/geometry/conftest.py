"""Random multi-view scenes for the geometry tests."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from kltnet_jax.geometry import rotation_from_axis_angle


def make_scene(
    rng: np.random.Generator,
    tracks: int,
    views: int,
    *,
    depth: float = 5.0,
    baseline: float = 0.5,
    rot: float = 0.1,
    noise: float = 0.0,
):
    """Points in front of cameras scattered around the origin, looking down +z.

    Returns float64 NumPy ``x (B, N, 2)`` (normalised, noisy), ``R (B, N, 3, 3)``, ``t (B, N, 3)``
    (world-to-camera), ``P (B, 3)`` ground truth and the noise-free ``x_clean``.
    """
    P = rng.normal(size=(tracks, 3)) * np.array([1.0, 1.0, 0.3]) + np.array([0.0, 0.0, depth])
    R = rotation_from_axis_angle(rng.normal(size=(tracks, views, 3)) * rot)
    C = rng.normal(size=(tracks, views, 3)) * baseline  # camera centres in the world
    t = -np.einsum("bnij,bnj->bni", R, C)
    Xc = np.einsum("bnij,bj->bni", R, P) + t
    x_clean = Xc[..., :2] / Xc[..., 2:]
    x = x_clean + rng.normal(size=x_clean.shape) * noise
    return x, R, t, P, x_clean


def random_weights(rng: np.random.Generator, shape: tuple[int, ...], scale: float = 1.0) -> np.ndarray:
    """Random symmetric PD 2x2 matrices ``(*shape, 2, 2)`` with condition number up to ~10."""
    a = rng.uniform(0, np.pi, size=shape)
    e = rng.uniform(0.1, 1.0, size=shape + (2,)) * scale
    c, s = np.cos(a), np.sin(a)
    Rm = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
    return Rm @ (e[..., :, None] * np.swapaxes(Rm, -1, -2))


@pytest.fixture
def scenes():
    """``scenes.make(rng, tracks, views, ...)`` and ``scenes.weights(rng, shape)``."""
    return SimpleNamespace(make=make_scene, weights=random_weights)
