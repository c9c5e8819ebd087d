"""Training losses (pure jnp).

- :func:`mol_loss` — SEA-RAFT's Mixture-of-Laplace flow loss (stage 1, CoarseFlowNet).
- :func:`epe` — masked mean end-point error (a metric beside the loss).

Every masked mean here divides by ``max(count, 1)`` and computes the masked-out terms on sanitised
inputs, so an empty mask gives exactly zero loss and zero gradient (never NaN), even when the
masked-out pixels hold NaN/inf ground truth.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

MOL_LOG_B_MAX = 10.0
"""Upper clamp of the wide component's log b (SEA-RAFT's ``var_max``); lower clamp is 0."""


def _masked_mean(x: Float[Array, "*s"], mask: Bool[Array, "*s"]) -> Float[Array, ""]:
    x = jnp.where(mask, x, 0.0)
    return x.sum() / jnp.maximum(mask.sum(), 1).astype(x.dtype)


def flow_mask(flow_gt: Float[Array, "*s 2"], valid: Bool[Array, "*s"] | None, max_flow: float) -> Bool[Array, "*s"]:
    """Pixels a flow loss uses: ``valid``, finite ground truth, and ``|flow_gt| < max_flow``."""
    finite = jnp.all(jnp.isfinite(flow_gt), axis=-1)
    safe = jnp.where(finite[..., None], flow_gt, 0.0)
    mask = finite & (jnp.sqrt(jnp.sum(safe**2, axis=-1)) < max_flow)
    if valid is not None:
        mask = mask & valid.astype(bool)
    return mask


def mol_nll(
    flow: Float[Array, "*s 2"], mol: Float[Array, "*s 3"], flow_gt: Float[Array, "*s 2"]
) -> Float[Array, "*s 2"]:
    """Per-pixel, per-axis negative log-likelihood of a two-component Laplace mixture, up to the
    constant ``log 2``.

    ``mol = [a0, a1, c]``: mixture weights ``pi = softmax(a0, a1)``, shared by x and y; component 0
    has ``log b = 0`` (b = 1), component 1 has ``log b = clip(c, 0, 10)``.  For error ``e = |gt - flow|``
    on one axis: ``nll = -logsumexp_k(log pi_k - log b_k - e / b_k)`` (SEA-RAFT, Eq. 5), computed
    with logsumexp so large errors or logits stay finite.
    """
    e = jnp.abs(flow_gt - flow)  # (*s, 2)
    log_pi = mol[..., :2] - jnp.logaddexp(mol[..., 0], mol[..., 1])[..., None]  # (*s, 2 comps)
    log_b1 = jnp.clip(mol[..., 2], 0.0, MOL_LOG_B_MAX)
    t0 = log_pi[..., 0:1] - e  # b = 1
    t1 = log_pi[..., 1:2] - log_b1[..., None] - e * jnp.exp(-log_b1)[..., None]
    return -jnp.logaddexp(t0, t1)


def mol_loss(
    flows: Float[Array, "n *s 2"],
    mols: Float[Array, "n *s 3"],
    flow_gt: Float[Array, "*s 2"],
    valid: Bool[Array, "*s"] | None = None,
    *,
    gamma: float = 0.85,
    max_flow: float = 400.0,
) -> Float[Array, ""]:
    """SEA-RAFT's sequence loss: ``sum_i gamma^(n-i-1) * mean_{masked pixels, x/y} mol_nll_i``.

    ``flows``/``mols``: the ``n`` per-iteration predictions (e.g. ``CoarseFlowOutput.flows``/``.mol``,
    at 1/4 resolution); ``flow_gt`` in the **same units** as ``flows`` (1/4-resolution pixels for
    CoarseFlowNet), and ``max_flow`` in those units too.  Masked: ``valid`` False, non-finite
    ground truth, ``|flow_gt| >= max_flow``.  An empty mask gives 0 with zero gradient.
    """
    mask = flow_mask(flow_gt, valid, max_flow)
    # Sanitise masked-out ground truth so neither the value nor the gradient sees NaN/inf there.
    gt = jnp.where(mask[..., None], flow_gt, 0.0)
    n = flows.shape[0]
    m2 = jnp.broadcast_to(mask[..., None], flow_gt.shape)
    total = jnp.zeros((), flows.dtype)
    for i in range(n):
        total = total + gamma ** (n - i - 1) * _masked_mean(mol_nll(flows[i], mols[i], gt), m2)
    return total


def l1_sequence_loss(
    flows: Float[Array, "n *s 2"],
    flow_gt: Float[Array, "*s 2"],
    valid: Bool[Array, "*s"] | None = None,
    *,
    gamma: float = 0.85,
    max_flow: float = 400.0,
) -> Float[Array, ""]:
    """RAFT's sequence loss ``sum_i gamma^(n-i-1) mean |flow_i - gt|_1`` (same masking and units as
    :func:`mol_loss`); an optional auxiliary term for stage 1."""
    mask = flow_mask(flow_gt, valid, max_flow)
    gt = jnp.where(mask[..., None], flow_gt, 0.0)
    n = flows.shape[0]
    total = jnp.zeros((), flows.dtype)
    for i in range(n):
        err = jnp.sum(jnp.abs(flows[i] - gt), axis=-1)
        total = total + gamma ** (n - i - 1) * _masked_mean(err, mask)
    return total


def epe(
    flow: Float[Array, "*s 2"],
    flow_gt: Float[Array, "*s 2"],
    valid: Bool[Array, "*s"] | None = None,
    *,
    max_flow: float = float("inf"),
) -> Float[Array, ""]:
    """Mean end-point error ``|flow - flow_gt|_2`` over the masked pixels (same mask rules as
    :func:`mol_loss`; 0 for an empty mask).  Units: those of the inputs."""
    mask = flow_mask(flow_gt, valid, max_flow)
    gt = jnp.where(mask[..., None], flow_gt, 0.0)
    sq = jnp.sum(jnp.where(mask[..., None], flow - gt, 0.0) ** 2, axis=-1)
    # Double where: sqrt's gradient at 0 is inf, so feed it 1 there and select 0 afterwards.
    pos = sq > 0
    norm = jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)
    return _masked_mean(norm, mask)


# ---------------------------------------------------------------------------------------------
# Stage 2 (TriPatchRefiner).  The triangulation loss lives beside the solver in
# ``kltnet_jax.geometry.triangulation_loss``.


def offset_l1(offset: Float[Array, "*s 2"], target: Float[Array, "*s 2"], mask: Bool[Array, "*s"]) -> Float[Array, ""]:
    """The paper's L_offset: mean over masked observations of ``|target - offset|_1`` with
    ``target = p_gt - p_coarse`` (full-resolution pixels; the L1 norm sums x and y)."""
    target = jnp.where(mask[..., None], target, 0.0)  # masked GT may be NaN (behind the camera)
    return _masked_mean(jnp.sum(jnp.abs(target - offset), axis=-1), mask)


def gaussian_nll(
    residual: Float[Array, "*s 2"], W: Float[Array, "*s 2 2"], mask: Bool[Array, "*s"]
) -> Float[Array, ""]:
    """Reprojection NLL baseline (paper R3/R4): ``0.5 r^T W r - 0.5 log det W`` per observation,
    up to ``log 2 pi``, with ``r = p_gt - p`` in pixels and W the predicted precision; mean over
    masked observations.  ``log det`` is taken of the symmetric 2x2 directly (clamped at a tiny
    positive value, so a degenerate W gives a large but finite loss)."""
    r = jnp.where(mask[..., None], residual, 0.0)
    quad = jnp.einsum("...i,...ij,...j->...", r, W, r)
    det = W[..., 0, 0] * W[..., 1, 1] - W[..., 0, 1] * W[..., 1, 0]
    logdet = jnp.log(jnp.maximum(det, 1e-30))
    return _masked_mean(0.5 * quad - 0.5 * logdet, mask)


def match_loss(
    f1: Float[Array, "h w C"],
    f2: Float[Array, "h w C"],
    flow: Float[Array, "h w 2"],
    valid: Bool[Array, "h w"],
) -> Float[Array, ""]:
    """Auxiliary stage-1 matching loss on the feature grid (GMFlow-style global matching): for every
    valid ``f1`` pixel, the cross-entropy between ``softmax_q <f1[p], f2[q]> / sqrt(C)`` over all
    ``f2`` pixels and the bilinear weights of the true match ``p + flow[p]`` on its 4 neighbouring
    pixels.  ``flow`` in feature-grid pixels; matches outside the map are masked out.  Trains the
    feature encoder to make the correlation peak at the true match directly."""
    h, w, C = f1.shape
    logits = jnp.einsum("ijc,klc->ijkl", f1, f2).reshape(h, w, h * w)
    logits = logits / jnp.sqrt(jnp.asarray(C, logits.dtype))
    logp = logits - jnp.max(logits, -1, keepdims=True)
    logp = logp - jnp.log(jnp.sum(jnp.exp(logp), -1, keepdims=True))
    finite = jnp.all(jnp.isfinite(flow), -1)
    fl = jnp.where(finite[..., None], flow, 0.0)
    ys, xs = jnp.meshgrid(jnp.arange(h, dtype=jnp.float32), jnp.arange(w, dtype=jnp.float32), indexing="ij")
    tx, ty = xs + fl[..., 0], ys + fl[..., 1]
    inside = (tx >= 0) & (tx <= w - 1) & (ty >= 0) & (ty <= h - 1)
    mask = valid.astype(bool) & finite & inside
    x0, y0 = jnp.floor(tx), jnp.floor(ty)
    ax, ay = tx - x0, ty - y0
    nll = jnp.zeros((h, w), logits.dtype)
    for dx, dy, wgt in ((0, 0, (1 - ax) * (1 - ay)), (1, 0, ax * (1 - ay)), (0, 1, (1 - ax) * ay), (1, 1, ax * ay)):
        qx = jnp.clip(x0 + dx, 0, w - 1).astype(jnp.int32)
        qy = jnp.clip(y0 + dy, 0, h - 1).astype(jnp.int32)
        lp = jnp.take_along_axis(logp, (qy * w + qx)[..., None], axis=-1)[..., 0]
        nll = nll - wgt * lp
    return _masked_mean(nll, mask)
