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
the patch: no image access; :func:`shifted_window`), and ``offset <- offset - H^-1 J^T r``.  Bias (and optionally gain)
is removed per window, as in normalised cross-correlation, since frames differ in exposure.
"""

from __future__ import annotations

from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from ._patches import patch_offsets


class LKResult(NamedTuple):
    """Result of :func:`lk_align_batch` (leading batch axis) or :func:`lk_align` (one patch)."""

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
    initial_cost: Float[Array, ""]
    """Weighted mean squared residual at the starting offset (``cost`` where not accepted)."""
    residual: Float[Array, "k w w"]
    """Normalised residual of the current window against each template at ``offset``."""


def _window_weights(window: int, sigma: float, dtype) -> Float[Array, "w w"]:
    if sigma <= 0:
        g = jnp.ones((window, window), dtype)
    else:
        d = patch_offsets(window, dtype)
        g = jnp.exp(-0.5 * jnp.sum(d * d, axis=-1) / (sigma * sigma))
    return g / jnp.sum(g)


def lk_align(
    template: Float[Array, "*k r r"],
    patch: Float[Array, "r r"],
    offset0: Float[Array, "2"],
    **kwargs,
) -> LKResult:
    """:func:`lk_align_batch` for one patch: ``template`` is ``(r, r)`` or a stack ``(k, r, r)``."""
    r = patch.shape[-1]
    if patch.shape != (r, r) or template.shape[-2:] != (r, r) or template.ndim not in (2, 3):
        raise ValueError(
            f"lk_align: template must be (r, r) or (k, r, r) and patch (r, r), got {template.shape}, {patch.shape}"
        )
    res = lk_align_batch(template.reshape((1, -1, r, r)), patch[None], offset0[None], **kwargs)
    return jax.tree.map(lambda a: a[0], res)


def shifted_window(
    patch: Float[Array, "B r r"],
    offset: Float[Array, "B 2"],
    window: int,
) -> Float[Array, "B w w"]:
    """The central ``window x window`` grid of each patch, shifted by ``offset`` (x, y) px and
    sampled bilinearly: ``bilinear_sample(patch, grid + offset)`` for ``|offset| <= (r - window) / 2``.

    A translation moves every sample by the same sub-pixel amount, so the four bilinear taps are
    four slices of one ``(window + 1)^2`` block per patch: one contiguous-block gather instead of
    ``4 * window^2`` scattered ones (5x faster for the tracker's 150 patches on XLA:CPU)."""
    r = patch.shape[-1]
    lo = (r - window) // 2
    floor = jnp.clip(jnp.floor(offset), -lo, lo - 1)  # the upper edge takes weight 1 on the +1 tap
    frac = offset - floor
    start = (floor + lo).astype(jnp.int32)
    block = jax.vmap(lambda p, sy, sx: jax.lax.dynamic_slice(p, (sy, sx), (window + 1, window + 1)))(
        patch, start[:, 1], start[:, 0]
    )
    fx, fy = frac[:, 0, None, None], frac[:, 1, None, None]
    top = block[:, :-1, :-1] * (1 - fx) + block[:, :-1, 1:] * fx
    bottom = block[:, 1:, :-1] * (1 - fx) + block[:, 1:, 1:] * fx
    return top * (1 - fy) + bottom * fy


def lk_align_batch(
    template: Float[Array, "B k r r"],
    patch: Float[Array, "B r r"],
    offset0: Float[Array, "B 2"],
    *,
    window: int = 21,
    iterations: int = 5,
    sigma: float = 0.0,
    gain: bool = True,
    min_eig: float = 1e-3,
    eps: float = 1e-2,
    template_mask: Float[Array, "B k r r"] | None = None,
    patch_mask: Float[Array, "B r r"] | None = None,
    adjoint: Literal["unrolled", "implicit"] = "unrolled",
) -> LKResult:
    """Align each ``patch`` to its ``k`` templates by translation, starting from ``offset0``;
    every field of the result has the leading batch axis ``B``.

    With ``k > 1`` the summed squared error against all templates is minimised (their Hessians
    and gradients add), which puts the answer between the templates' own optima, each weighted by
    its texture.  ``window`` (odd, at most ``r - 2``: the template gradient uses central
    differences) is the side of the compared central window; ``sigma`` > 0 weights it by a
    Gaussian (px), 0 uniformly.  ``gain`` normalises each window to unit contrast (else only the
    mean is removed); ``eps`` is the contrast floor of that normalisation, in intensity units of
    the inputs.  ``min_eig`` (normalised-intensity^2 per px^2, per window pixel and template) is
    the texture test of Shi-Tomasi/KLT.  The offset is kept within ``+-(r - window) / 2`` so every
    sample stays inside ``patch``.

    ``template_mask`` / ``patch_mask`` (1 for a real pixel, 0 where the patch read the replicated
    border: :func:`kltnet_jax.ops.patch_mask`) restrict every sum (means, contrasts, Hessian,
    residual, the texture test) to window pixels that are real in the template, in its
    gradient's four neighbours and, at the starting offset, in the current patch; each
    template's weights are renormalised over what is left.  Without them every pixel counts.

    ``adjoint`` says how gradients reach the inputs (patches, templates, ``offset0``).
    ``unrolled``: through every Gauss-Newton iteration, as written (exact for the program, and
    what a few iterations from a learned start give).  ``implicit``: the implicit function theorem
    at the answer, where the steepest-descent image of the residual vanishes (``b(o*) = 0``):
    ``do*/dtheta = -(db/do)^-1 db/dtheta``, with ``db/do`` the exact 2x2 Jacobian at ``o*`` (not the
    inverse-compositional Hessian).  That is the derivative of the converged alignment: it does not
    depend on ``offset0`` (zero gradient there for accepted tracks), needs no stored iterations,
    and is exact only where the iterations converged.  Rejected tracks pass ``offset0`` through.
    Values are the same for both.

    Written on whole batches (no vmap of a per-patch loop): the per-patch form ran ~5x slower on
    XLA:CPU for the tracker's 150 tracks.
    """
    if adjoint not in ("unrolled", "implicit"):
        raise ValueError(f"lk_align_batch: adjoint must be 'unrolled' or 'implicit', got {adjoint!r}")
    if (
        patch.ndim != 3
        or template.ndim != 4
        or template.shape[0] != patch.shape[0]
        or template.shape[-2:] != patch.shape[-2:]
        or patch.shape[-1] != patch.shape[-2]
    ):
        raise ValueError(
            f"lk_align_batch: template must be (B, k, r, r) and patch (B, r, r), got {template.shape}, {patch.shape}"
        )
    r = patch.shape[-1]
    if window % 2 == 0 or window < 3 or window > r - 2:
        raise ValueError(f"lk_align: window must be odd, >= 3 and <= r - 2 = {r - 2}, got {window}")
    k = template.shape[1]
    dtype = template.dtype
    lo = (r - window) // 2
    limit = float(lo)
    g = _window_weights(window, sigma, dtype)
    c, c_left, c_right = slice(lo, lo + window), slice(lo - 1, lo + window - 1), slice(lo + 1, lo + window + 1)
    start = jnp.clip(offset0, -limit, limit)
    if template_mask is None and patch_mask is None:
        g_flat = g.reshape(-1)

        def wsum(v):  # weighted sum over the window
            # A matvec: XLA:CPU runs it as a dot, where a multiply-and-reduce over the window became
            # one slow small reduction fusion per call (LK with 150 tracks 2.3-2.8 vs 3.1-3.3 ms).
            return v.reshape(v.shape[:-2] + (-1,)) @ g_flat

        wg = g[None, None]
    else:
        B = patch.shape[0]
        tm = jnp.ones((B, k, r, r), dtype) if template_mask is None else jax.lax.stop_gradient(template_mask)
        # A gradient is real where the pixel and its four central-difference neighbours are.
        tm = tm[:, :, c, c] * tm[:, :, c, c_left] * tm[:, :, c, c_right] * tm[:, :, c_left, c] * tm[:, :, c_right, c]
        if patch_mask is not None:
            tm = tm * shifted_window(jax.lax.stop_gradient(patch_mask), jax.lax.stop_gradient(start), window)[:, None]
        wg = g[None, None] * tm
        wg = wg / jnp.maximum(jnp.sum(wg, axis=(-2, -1), keepdims=True), jnp.finfo(dtype).tiny)

        def wsum(v):  # per-track, per-template weights: (B, 1 or k, w, w) -> (B, k)
            return jnp.sum(v * wg, axis=(-2, -1))

    # Template windows and their central-difference gradients, normalised like the samples will be.
    t_raw = template[:, :, c, c]
    mean_t = wsum(t_raw)[..., None, None]
    if gain:
        scale_t = jnp.sqrt(wsum((t_raw - mean_t) ** 2) + eps * eps)[..., None, None]
    else:
        scale_t = jnp.ones_like(mean_t)
    t = (t_raw - mean_t) / scale_t
    gx = 0.5 * (template[:, :, c, c_right] - template[:, :, c, c_left]) / scale_t
    gy = 0.5 * (template[:, :, c_right, c] - template[:, :, c_left, c]) / scale_t
    hxx, hxy, hyy = (wsum(a * b).sum(1) for a, b in ((gx, gx), (gx, gy), (gy, gy)))
    det = hxx * hyy - hxy * hxy
    min_eigval = 0.5 * (hxx + hyy - jnp.sqrt(jnp.maximum((hxx - hyy) ** 2 + 4 * hxy * hxy, 0.0)))
    textured = min_eigval >= min_eig * k
    safe_det = jnp.where(textured, det, 1.0)
    wgx, wgy = wg * gx, wg * gy

    def residual(offset):
        # Normalised over each template's own pixels (the same for all templates without masks).
        s = shifted_window(patch, offset, window)[:, None]
        s = s - wsum(s)[..., None, None]
        if gain:
            s = s / jnp.sqrt(wsum(s * s) + eps * eps)[..., None, None]
        return s - t

    cost_of = lambda res: wsum(res * res).sum(1) / k  # noqa: E731

    def steepest(res):  # J^T r of the inverse-compositional form: zero at the answer
        return jnp.stack([jnp.sum(wgx * res, axis=(1, 2, 3)), jnp.sum(wgy * res, axis=(1, 2, 3))], -1)

    offset, cost0 = start, None
    # A Python loop: a handful of iterations, and XLA fuses across them (a scan did not help).
    for _ in range(iterations):
        res = residual(offset)
        if cost0 is None:
            cost0 = cost_of(res)
        sd = steepest(res)
        bx, by = sd[:, 0], sd[:, 1]
        # 2x2 solve in closed form (the Hessian is fixed: inverse compositional).
        dx = (hyy * bx - hxy * by) / safe_det
        dy = (hxx * by - hxy * bx) / safe_det
        offset = jnp.clip(offset - jnp.stack([dx, dy], -1), -limit, limit)
    if adjoint == "implicit" and iterations > 0:
        offset = _implicit(lambda o: steepest(residual(o)), offset)
    res = residual(offset)
    cost = cost_of(res)
    if cost0 is None:
        cost0 = cost
    inside = jnp.all(jnp.abs(offset0) <= limit, axis=-1)
    accepted = textured & inside & (cost <= cost0)
    hessian = jnp.stack([jnp.stack([hxx, hxy], -1), jnp.stack([hxy, hyy], -1)], -2)
    return LKResult(
        offset=jnp.where(accepted[:, None], offset, offset0),
        hessian=hessian,
        cost=jnp.where(accepted, cost, cost0),
        accepted=accepted,
        initial_cost=cost0,
        residual=res,
    )


def _implicit(b, o: Float[Array, "B 2"]) -> Float[Array, "B 2"]:
    """``o`` in value, with the implicit-function gradient of the root of ``b`` (per track, 2 -> 2)
    at ``o``: ``o* - A^-1 (b(o*) - sg(b(o*)))``, ``A = sg(db/do)``, whose value is ``o*`` exactly and
    whose derivative is ``-A^-1 db/dtheta``."""
    o = jax.lax.stop_gradient(o)
    # Tracks are independent, so one tangent per axis for all tracks gives the per-track 2x2 Jacobian.
    cols = [jax.jvp(b, (o,), (jnp.zeros_like(o).at[:, i].set(1.0),))[1] for i in range(2)]
    A = jax.lax.stop_gradient(jnp.stack(cols, -1))  # (B, 2, 2): A[:, r, c] = db_r / do_c
    det = A[:, 0, 0] * A[:, 1, 1] - A[:, 0, 1] * A[:, 1, 0]
    det = jnp.where(jnp.abs(det) > jnp.finfo(o.dtype).tiny, det, 1.0)
    v = b(o)
    v = v - jax.lax.stop_gradient(v)
    dx = (A[:, 1, 1] * v[:, 0] - A[:, 0, 1] * v[:, 1]) / det
    dy = (A[:, 0, 0] * v[:, 1] - A[:, 1, 0] * v[:, 0]) / det
    return o - jnp.stack([dx, dy], -1)
