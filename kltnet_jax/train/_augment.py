"""Stage-1 augmentation of one flow pair ``(img1, img2, flow, valid)``: pure JAX, per example.

Callers ``jax.vmap`` over a batch with one key per example. Conventions: images are float in
[0, 1], ``(H, W)`` or ``(H, W, C)``; ``flow[y, x] = (dx, dy)`` is the motion of the pixel centred at
``(x, y)`` of ``img1`` in ``img2``; ``valid`` is ``(H', W')`` bool. Flow and validity may be given at
``1/stride`` of the image resolution (e.g. stride 4 for the 1/4-resolution flow of CoarseFlowNet),
then in low-resolution pixels; the crop window is aligned to the stride so both grids stay
registered, and flipping a width divisible by the stride maps the low-resolution grid onto itself.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, PRNGKeyArray


@dataclasses.dataclass(frozen=True)
class ColorJitterConfig:
    """Random colour jitter of each image of a pair (values stay in [0, 1])."""

    enabled: bool = True
    """Apply the jitter at all (``augment_pair``); a flag rather than an optional config so the
    command line stays flat (``--augment.photometric.no-enabled``)."""
    brightness: float = 0.3
    """Multiplicative brightness factor drawn from ``[1 - brightness, 1 + brightness]``."""
    contrast: float = 0.3
    """Contrast factor drawn from ``[1 - contrast, 1 + contrast]``, about the image mean."""
    gamma: float = 0.2
    """Gamma exponent drawn from ``[1 - gamma, 1 + gamma]``."""
    noise_std: float = 0.0
    """Additive Gaussian noise with a standard deviation drawn from ``[0, noise_std]``; 0 disables."""
    asymmetric_prob: float = 0.2
    """Probability that the two images get independent jitter; otherwise both share one draw, so
    most pairs keep brightness constancy (as RAFT trains)."""


@dataclasses.dataclass(frozen=True)
class AugmentConfig:
    """Crop, flip and photometric augmentation of stage-1 flow pairs."""

    crop_size: tuple[int, int] | None = None
    """``(height, width)`` of the random crop in image pixels (multiples of ``flow_stride``); None
    keeps the full frame."""
    flow_stride: int = 1
    """Image pixels per flow pixel (4 when the flow is at 1/4 resolution)."""
    hflip_prob: float = 0.5
    """Probability of a horizontal flip (the flow's x component is negated)."""
    photometric: ColorJitterConfig = ColorJitterConfig()
    """Colour jitter settings (``photometric.enabled`` switches it off)."""


def _jitter_one(key: PRNGKeyArray, img: Float[Array, "H W *C"], cfg: ColorJitterConfig) -> Float[Array, "H W *C"]:
    dtype = img.dtype
    kb, kc, kg, kn, ks = jax.random.split(key, 5)
    b = jax.random.uniform(kb, minval=1.0 - cfg.brightness, maxval=1.0 + cfg.brightness)
    c = jax.random.uniform(kc, minval=1.0 - cfg.contrast, maxval=1.0 + cfg.contrast)
    g = jax.random.uniform(kg, minval=1.0 - cfg.gamma, maxval=1.0 + cfg.gamma)
    # Clip after each stage: contrast about the mean and the noise can leave [0, 1], and the power
    # of a negative number would be NaN.
    img = jnp.clip(img * b, 0.0, 1.0)
    img = jnp.clip((img - jnp.mean(img)) * c + jnp.mean(img), 0.0, 1.0)
    img = img**g
    if cfg.noise_std > 0:
        sigma = jax.random.uniform(ks, maxval=cfg.noise_std)
        img = jnp.clip(img + sigma * jax.random.normal(kn, img.shape, img.dtype), 0.0, 1.0)
    return img.astype(dtype)


def photometric(
    key: PRNGKeyArray,
    img1: Float[Array, "H W *C"],
    img2: Float[Array, "H W *C"],
    cfg: ColorJitterConfig = ColorJitterConfig(),
) -> tuple[Float[Array, "H W *C"], Float[Array, "H W *C"]]:
    """Jitter brightness, contrast and gamma (and optionally add noise) of both images; with
    probability ``cfg.asymmetric_prob`` each image gets its own draw, otherwise they share one.
    Geometry is untouched, so flow and validity need no change."""
    k_sym, k1, k2 = jax.random.split(key, 3)
    asym = jax.random.uniform(k_sym) < cfg.asymmetric_prob
    out1 = _jitter_one(k1, img1, cfg)
    # Sharing a draw means reusing image 1's key for image 2 (noise included: same sigma and field).
    k2_used = jax.random.wrap_key_data(jnp.where(asym, jax.random.key_data(k2), jax.random.key_data(k1)))
    out2 = _jitter_one(k2_used, img2, cfg)
    return out1, out2


def random_crop(
    key: PRNGKeyArray,
    img1: Float[Array, "H W *C"],
    img2: Float[Array, "H W *C"],
    flow: Float[Array, "h w 2"],
    valid: Bool[Array, "h w"],
    size: tuple[int, int],
    stride: int = 1,
) -> tuple[Float[Array, "Hc Wc *C"], Float[Array, "Hc Wc *C"], Float[Array, "hc wc 2"], Bool[Array, "hc wc"]]:
    """Crop the same window out of all four arrays; flow values are relative displacements, so a
    common window leaves them unchanged.

    ``size`` is in image pixels; flow/valid are at ``1/stride`` resolution and cropped at
    ``offset / stride`` with size ``size / stride``. The top-left corner is uniform over
    stride-aligned positions.
    """
    H, W = img1.shape[:2]
    hc, wc = size
    if img2.shape != img1.shape:
        raise ValueError(f"img1 {img1.shape} and img2 {img2.shape} differ")
    if flow.shape[:2] != (H // stride, W // stride) or valid.shape != flow.shape[:2] or H % stride or W % stride:
        raise ValueError(
            f"images {img1.shape[:2]} need flow/valid at 1/{stride} resolution "
            f"({H // stride}, {W // stride}), got flow {flow.shape}, valid {valid.shape}"
        )
    if hc % stride or wc % stride:
        raise ValueError(f"crop size {size} must be a multiple of the flow stride {stride}")
    if hc > H or wc > W:
        raise ValueError(f"crop size {size} exceeds the image size {(H, W)}")
    ky, kx = jax.random.split(key)
    # Offsets in flow pixels; the image offset is stride times that.
    oy = jax.random.randint(ky, (), 0, (H - hc) // stride + 1)
    ox = jax.random.randint(kx, (), 0, (W - wc) // stride + 1)

    def crop(a, oy, ox, h, w):
        start = (oy, ox) + (0,) * (a.ndim - 2)
        return jax.lax.dynamic_slice(a, start, (h, w) + a.shape[2:])

    fh, fw = hc // stride, wc // stride
    return (
        crop(img1, oy * stride, ox * stride, hc, wc),
        crop(img2, oy * stride, ox * stride, hc, wc),
        crop(flow, oy, ox, fh, fw),
        crop(valid, oy, ox, fh, fw),
    )


def hflip(
    img1: Float[Array, "H W *C"],
    img2: Float[Array, "H W *C"],
    flow: Float[Array, "h w 2"],
    valid: Bool[Array, "h w"],
) -> tuple[Float[Array, "H W *C"], Float[Array, "H W *C"], Float[Array, "h w 2"], Bool[Array, "h w"]]:
    """Mirror all four left-right: pixel ``x`` moves to ``W - 1 - x``, so a motion ``dx`` becomes
    ``-dx`` (``dy`` unchanged)."""
    flow = jnp.flip(flow, axis=1)
    flow = jnp.stack([-flow[..., 0], flow[..., 1]], axis=-1)
    return jnp.flip(img1, axis=1), jnp.flip(img2, axis=1), flow, jnp.flip(valid, axis=1)


def random_hflip(
    key: PRNGKeyArray,
    img1: Float[Array, "H W *C"],
    img2: Float[Array, "H W *C"],
    flow: Float[Array, "h w 2"],
    valid: Bool[Array, "h w"],
    prob: float = 0.5,
) -> tuple[Float[Array, "H W *C"], Float[Array, "H W *C"], Float[Array, "h w 2"], Bool[Array, "h w"]]:
    """``hflip`` with probability ``prob`` (a traced choice: one compiled function for both)."""
    do = jax.random.uniform(key) < prob
    flipped = hflip(img1, img2, flow, valid)
    return tuple(jnp.where(do, f, a) for f, a in zip(flipped, (img1, img2, flow, valid)))


def augment_pair(
    key: PRNGKeyArray,
    img1: Float[Array, "H W *C"],
    img2: Float[Array, "H W *C"],
    flow: Float[Array, "h w 2"],
    valid: Bool[Array, "h w"],
    cfg: AugmentConfig = AugmentConfig(),
) -> tuple[Float[Array, "Hc Wc *C"], Float[Array, "Hc Wc *C"], Float[Array, "hc wc 2"], Bool[Array, "hc wc"]]:
    """Crop, then flip, then colour-jitter one pair (each step optional per ``cfg``)."""
    k_crop, k_flip, k_photo = jax.random.split(key, 3)
    if cfg.crop_size is not None:
        img1, img2, flow, valid = random_crop(k_crop, img1, img2, flow, valid, cfg.crop_size, cfg.flow_stride)
    if cfg.hflip_prob > 0:
        img1, img2, flow, valid = random_hflip(k_flip, img1, img2, flow, valid, cfg.hflip_prob)
    if cfg.photometric.enabled:
        img1, img2 = photometric(k_photo, img1, img2, cfg.photometric)
    return img1, img2, flow, valid
