"""Per-frame photometric effects: global gain and gamma (illumination), sensor noise, quantisation;
with ``PhotometricConfig.sensor``: shot noise, vignetting, auto-exposure steps and JPEG."""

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
    shot_noise: float = 0.0
    """Shot-noise coefficient (variance per grey level); 0 without the sensor model."""
    vignetting: float = 0.0
    """Corner darkening (0: none)."""
    jpeg_quality: int | None = None
    """JPEG quality the frames are stored at, or None."""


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
    photo = Photometry(
        gain=_bounded_walk(rng, frames, *cfg.gain, cfg.gain_step),
        gamma=_bounded_walk(rng, frames, *cfg.gamma, cfg.gamma_step),
        noise_sigma=float(rng.uniform(*cfg.noise_sigma)),
        blur=bool(rng.random() < cfg.motion_blur_prob),
        exposure=float(rng.uniform(*cfg.exposure)),
    )
    sc = cfg.sensor
    if sc is None:  # no further draws: sequences of the older presets stay bit-identical
        return photo
    jumps = np.where(rng.random(frames) < sc.exposure_jump_prob, rng.uniform(*sc.exposure_jump, frames), 1.0)
    jpeg = bool(rng.random() < sc.jpeg_prob)
    quality = int(rng.integers(sc.jpeg_quality[0], sc.jpeg_quality[1] + 1))
    return dataclasses.replace(
        photo,
        gain=photo.gain * np.cumprod(jumps),
        shot_noise=float(rng.uniform(*sc.shot_noise)),
        vignetting=float(rng.uniform(*sc.vignetting)),
        jpeg_quality=quality if jpeg else None,
    )


@jax.jit
def _apply(rgb, gain, gamma, sigma, key):
    x = jnp.clip(rgb, 0.0, 255.0) / 255.0
    x = jnp.where(gamma == 1.0, x, x**gamma) * (255.0 * gain)
    x = x + sigma * jax.random.normal(key, x.shape, jnp.float32)
    return jnp.clip(jnp.rint(x), 0, 255).astype(jnp.uint8)


@jax.jit
def _apply_sensor(rgb, gain, gamma, sigma, shot, vignetting, key):
    H, W = rgb.shape[:2]
    y, x = jnp.meshgrid(jnp.arange(H, dtype=jnp.float32), jnp.arange(W, dtype=jnp.float32), indexing="ij")
    cy, cx = (H - 1) / 2.0, (W - 1) / 2.0
    r2 = ((x - cx) ** 2 + (y - cy) ** 2) / (cx * cx + cy * cy)
    x = jnp.clip(rgb, 0.0, 255.0) / 255.0
    x = jnp.where(gamma == 1.0, x, x**gamma) * (255.0 * gain) * (1.0 - vignetting * r2)[..., None]
    std = jnp.sqrt(sigma * sigma + shot * jnp.clip(x, 0.0, 255.0))
    x = x + std * jax.random.normal(key, x.shape, jnp.float32)
    return jnp.clip(jnp.rint(x), 0, 255).astype(jnp.uint8)


def vignetting_gain(height: int, width: int, strength: float) -> Float[np.ndarray, "H W"]:
    """The sensor model's vignetting: ``1 - strength * (r / r_corner)^2`` about the image centre."""
    y, x = np.mgrid[0:height, 0:width].astype(np.float64)
    cy, cx = (height - 1) / 2, (width - 1) / 2
    return 1.0 - strength * ((x - cx) ** 2 + (y - cy) ** 2) / (cx * cx + cy * cy)


def apply_photometry(
    rgb: Float[np.ndarray, "H W 3"],
    gain: float,
    gamma: float,
    noise_sigma: float,
    rng: np.random.Generator,
    shot_noise: float = 0.0,
    vignetting: float = 0.0,
    jpeg_quality: int | None = None,
) -> UInt8[np.ndarray, "H W 3"]:
    """``255 * gain * (rgb / 255) ** gamma * vignetting + noise``, rounded to uint8, then JPEG
    round-tripped at ``jpeg_quality`` if given; the noise has variance ``noise_sigma^2 +
    shot_noise * I``.

    Runs under jit (on CPU several times faster than NumPy for 640x480); the noise key is drawn
    from ``rng`` so the result stays a deterministic function of the sequence seed.  Without the
    sensor terms it is the original computation (same program, same numbers).
    """
    key = jax.random.key(int(rng.integers(2**31)))
    args = jnp.asarray(rgb, jnp.float32), jnp.float32(gain), jnp.float32(gamma), jnp.float32(noise_sigma)
    if shot_noise == 0.0 and vignetting == 0.0:
        out = np.asarray(_apply(*args, key))
    else:
        out = np.asarray(_apply_sensor(*args, jnp.float32(shot_noise), jnp.float32(vignetting), key))
    if jpeg_quality is not None:
        import cv2

        ok, buf = cv2.imencode(".jpg", out[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
        if not ok:
            raise RuntimeError("JPEG encoding failed")
        out = cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1]
    return np.ascontiguousarray(out)
