"""Per-frame photometric effects: global gain and gamma (illumination), sensor noise, quantisation."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Float, UInt8

from .config import PhotometricConfig


@dataclasses.dataclass(frozen=True)
class Photometry:
    """Per-frame effect parameters drawn for one sequence."""

    gain: np.ndarray
    """``(T,)`` global gain."""
    gamma: np.ndarray
    """``(T,)`` gamma applied to intensities in [0, 1]."""
    noise_sigma: float
    """Gaussian noise standard deviation (grey levels)."""
    blur: bool
    """Whether frames are motion-blurred."""
    exposure: float
    """Exposure as a fraction of the frame interval (used when ``blur``)."""


def _bounded_walk(rng: np.random.Generator, n: int, lo: float, hi: float, step: float) -> np.ndarray:
    x = np.empty(n)
    x[0] = rng.uniform(lo, hi)
    for i in range(1, n):
        v = x[i - 1] + rng.normal(0.0, step)
        x[i] = 2 * hi - v if v > hi else (2 * lo - v if v < lo else v)  # reflect at the bounds
    return np.clip(x, lo, hi)


def draw_photometry(cfg: PhotometricConfig, frames: int, rng: np.random.Generator) -> Photometry:
    """Smooth random gain/gamma walks, a noise level and the blur decision for one sequence."""
    if not cfg.enabled:
        return Photometry(np.ones(frames), np.ones(frames), 0.0, False, 0.0)
    return Photometry(
        gain=_bounded_walk(rng, frames, *cfg.gain, cfg.gain_step),
        gamma=_bounded_walk(rng, frames, *cfg.gamma, cfg.gamma_step),
        noise_sigma=float(rng.uniform(*cfg.noise_sigma)),
        blur=bool(rng.random() < cfg.motion_blur_prob),
        exposure=float(rng.uniform(*cfg.exposure)),
    )


@jax.jit
def _apply(rgb, gain, gamma, sigma, key):
    x = jnp.clip(rgb, 0.0, 255.0) / 255.0
    x = jnp.where(gamma == 1.0, x, x ** gamma) * (255.0 * gain)
    x = x + sigma * jax.random.normal(key, x.shape, jnp.float32)
    return jnp.clip(jnp.rint(x), 0, 255).astype(jnp.uint8)


def apply_photometry(
    rgb: Float[np.ndarray, "H W 3"], gain: float, gamma: float, noise_sigma: float, rng: np.random.Generator
) -> UInt8[np.ndarray, "H W 3"]:
    """``255 * gain * (rgb / 255) ** gamma + noise``, rounded to uint8.

    Runs under jit (on CPU several times faster than NumPy for 640x480); the noise key is drawn
    from ``rng`` so the result stays a deterministic function of the sequence seed.
    """
    key = jax.random.key(int(rng.integers(2**31)))
    out = _apply(jnp.asarray(rgb, jnp.float32), jnp.float32(gain), jnp.float32(gamma),
                 jnp.float32(noise_sigma), key)
    return np.asarray(out)
