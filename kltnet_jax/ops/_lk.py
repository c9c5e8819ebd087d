"""Translation-only Lucas-Kanade alignment of one patch to a template (pure jnp, differentiable).

The refiner's learned readout regresses an offset from stride-4 cost volumes and has no built-in
zero: two aligned patches do not map to offset 0 exactly.  Gauss-Newton on the photometric error
has one: if the current patch, sampled at the estimated offset, equals the template, the
residual, the gradient and the update are all zero, and a small residual shift is removed with
gain ~1 (what makes OpenCV's KLT precise to a few hundredths of a pixel on exact shifts).

Conventions: patches are ``(r, r)`` grids with pixel centres at integers, row ``i``/column ``j``
at ``(j - h, i - h)`` from their centre, ``h = (r - 1) / 2`` (``extract_patches``); offsets are
``(x, y)`` pixels from the patch centre.  The template is the reference appearance centred on the
point; the current patch is centred at the coarse position, so the returned offset is the
correction to add to that position.

Inverse compositional form (Baker & Matthews 2004): the template's gradient and Hessian are
computed once, each iteration samples the current patch at ``offset + grid`` bilinearly (inside
the patch: no image access), and ``offset <- offset - H^-1 J^T r``.  Bias (and optionally gain)
is removed per window, as in normalised cross-correlation, since frames differ in exposure.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from ._patches import patch_offsets
from ._sampling import bilinear_sample


class LKResult(NamedTuple):
    """Result of :func:`lk_align` for one patch."""

    offset: Float[Array, "2"]
    """Refined ``(x, y)`` offset of the template's centre from the current patch's centre, px."""
    hessian: Float[Array, "2 2"]
    """``sum_k g_k J_k^T J_k`` of the (normalised) template over the window: the information of
    the alignment per unit residual variance (intensity^2 / px^2)."""
    cost: Float[Array, ""]
    """Weighted mean squared residual at ``offset`` (normalised intensities)."""
    accepted: Bool[Array, ""]
    """False where the initial offset was kept: too little texture (min eigenvalue of the mean
    Hessian below ``min_eig``), the start outside the patch, or a cost that did not decrease."""


def _window_weights(window: int, sigma: float, dtype) -> Float[Array, "w w"]:
    if sigma <= 0:
        g = jnp.ones((window, window), dtype)
    else:
        d = patch_offsets(window, dtype)
        g = jnp.exp(-0.5 * jnp.sum(d * d, axis=-1) / (sigma * sigma))
    return g / jnp.sum(g)


def _normalise(v: Float[Array, "w w"], g: Float[Array, "w w"], gain: bool, eps: float) -> Float[Array, "w w"]:
    v = v - jnp.sum(g * v)
    if gain:
        v = v / jnp.sqrt(jnp.sum(g * v * v) + eps * eps)
    return v


def lk_align(
    template: Float[Array, "*k r r"],
    patch: Float[Array, "r r"],
    offset0: Float[Array, "2"],
    *,
    window: int = 21,
    iterations: int = 5,
    sigma: float = 0.0,
    gain: bool = True,
    min_eig: float = 1e-3,
    eps: float = 1e-2,
) -> LKResult:
    """Align ``patch`` to ``template`` by translation, starting from ``offset0``.

    ``template`` is one ``(r, r)`` patch or a stack ``(k, r, r)``: then the summed squared error
    against all of them is minimised (their Hessians and gradients add), which puts the answer
    between the templates' own optima, each weighted by its texture.
    ``window`` (odd, at most ``r - 2``: the template gradient uses central differences) is the
    side of the compared central window; ``sigma`` > 0 weights it by a Gaussian (px), 0 uniformly.
    ``gain`` normalises each window to unit contrast (else only the mean is removed); ``eps`` is
    the contrast floor of that normalisation, in intensity units of the inputs.  ``min_eig``
    (normalised-intensity^2 per px^2, per window pixel and template) is the texture test of
    Shi-Tomasi/KLT.  The offset is kept within ``+-(r - window) / 2`` so every sample stays inside
    ``patch``.
    """
    r = patch.shape[-1]
    if patch.shape != (r, r) or template.shape[-2:] != (r, r) or template.ndim not in (2, 3):
        raise ValueError(f"lk_align: template must be (r, r) or (k, r, r) and patch (r, r), got {template.shape}, {patch.shape}")
    if window % 2 == 0 or window < 3 or window > r - 2:
        raise ValueError(f"lk_align: window must be odd, >= 3 and <= r - 2 = {r - 2}, got {window}")
    templates = template.reshape((-1, r, r))
    k = templates.shape[0]
    dtype = template.dtype
    h, hw = (r - 1) // 2, (window - 1) // 2
    limit = float(h - hw)
    g2 = _window_weights(window, sigma, dtype)
    g = g2[None]  # broadcast over the templates
    grid = patch_offsets(window, dtype) + h  # window sample positions in patch pixels

    # Template windows and their central-difference gradients, normalised like the samples will be.
    lo, hi = h - hw, h + hw + 1
    t_raw = templates[:, lo:hi, lo:hi]
    mean_t = jnp.sum(g * t_raw, axis=(-2, -1), keepdims=True)
    if gain:
        scale_t = jnp.sqrt(jnp.sum(g * (t_raw - mean_t) ** 2, axis=(-2, -1), keepdims=True) + eps * eps)
    else:
        scale_t = jnp.ones((k, 1, 1), dtype)
    t = (t_raw - mean_t) / scale_t
    gx = 0.5 * (templates[:, lo:hi, lo + 1 : hi + 1] - templates[:, lo:hi, lo - 1 : hi - 1]) / scale_t
    gy = 0.5 * (templates[:, lo + 1 : hi + 1, lo:hi] - templates[:, lo - 1 : hi - 1, lo:hi]) / scale_t
    hxx, hxy, hyy = jnp.sum(g * gx * gx), jnp.sum(g * gx * gy), jnp.sum(g * gy * gy)
    hessian = jnp.array([[hxx, hxy], [hxy, hyy]])
    det = hxx * hyy - hxy * hxy
    tr = hxx + hyy
    min_eigval = 0.5 * (tr - jnp.sqrt(jnp.maximum((hxx - hyy) ** 2 + 4 * hxy * hxy, 0.0)))
    textured = min_eigval >= min_eig * k
    safe_det = jnp.where(textured, det, 1.0)

    def residual(offset):
        s, _ = bilinear_sample(patch, grid + offset[None, None, :], mode="edge")
        return _normalise(s, g2, gain, eps)[None] - t

    def body(offset, _):
        res = residual(offset)
        bx, by = jnp.sum(g * gx * res), jnp.sum(g * gy * res)
        # 2x2 solve in closed form (the Hessian is fixed: inverse compositional).
        dx = (hyy * bx - hxy * by) / safe_det
        dy = (hxx * by - hxy * bx) / safe_det
        return jnp.clip(offset - jnp.stack([dx, dy]), -limit, limit), None

    start = jnp.clip(offset0, -limit, limit)
    offset, _ = jax.lax.scan(body, start, None, length=iterations)
    cost0 = jnp.sum(g * residual(start) ** 2) / k
    cost = jnp.sum(g * residual(offset) ** 2) / k
    inside = jnp.all(jnp.abs(offset0) <= limit)
    accepted = textured & inside & (cost <= cost0)
    return LKResult(
        offset=jnp.where(accepted, offset, offset0),
        hessian=hessian,
        cost=jnp.where(accepted, cost, cost0),
        accepted=accepted,
    )
