"""The KLTNet recurrence over a sequence: coarse flow, three patches, refinement (paper, Fig. 2a).

For ``j = 1..N-1``::

    p_coarse_j = p_{j-1} + f_coarse(p_{j-1})          (CoarseFlowNet's flow, sampled bilinearly)
    X_{j-1} = patch(I_{j-1}, p_{j-1}),  X_j = patch(I_j, p_coarse_j),  X_0 = patch(I_0, p_0) (fixed)
    offset_j, W_j = TriPatchRefiner(X_0, X_{j-1}, X_j, f_coarse, f_prev = p_{j-1} - p_{j-2})
    p_j = p_coarse_j + offset_j

``p_{j-1}`` is detached before use (the paper's training recipe): gradients reach the refiner's
parameters through every step, never through the temporal chain of positions.  Written as a
``lax.scan`` so one compiled step serves every frame; the offline tracker and stage-2 training
share it.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from kltnet_jax.ops import extract_patches, in_border, lk_align_batch, patch_mask

from ._coarse_flow import sparse_flow
from ._refiner import RefinerOutput

RefineFn = Callable[..., RefinerOutput]
"""``refine(x0, x_prev, x_cur, f_coarse, f_prev) -> RefinerOutput`` for a batch of tracks."""


class Unrolled(NamedTuple):
    """Per-frame outputs for frames ``1..N-1`` (leading axis ``N-1``), ``P`` tracks."""

    positions: Float[Array, "Nm1 P 2"]
    """Refined positions p_j (full-resolution pixels)."""
    coarse: Float[Array, "Nm1 P 2"]
    """p_coarse_j = p_{j-1} + f_coarse (with p_{j-1} detached)."""
    offset: Float[Array, "Nm1 P 2"]
    W: Float[Array, "Nm1 P 2 2"]
    scale: Float[Array, "Nm1 P"]
    raw: Float[Array, "Nm1 P 3"]
    patch_valid: Bool[Array, "Nm1 P"]
    """Both p_{j-1} and p_coarse_j are at least 1 px inside their images
    (:func:`kltnet_jax.ops.in_border`, VINS-Mono's rule); the patches around them read the
    replicated border where they leave the image, and the LK readout weighs only real pixels."""
    refined_inside: Bool[Array, "Nm1 P"]
    """The refined position p_j is at least 1 px inside frame j (else the track has left the
    image)."""
    start: Float[Array, "Nm1 P 2"] | None = None
    """The refiner's offset before its LK readout (``RefinerOutput.start``; None without one)."""


def refine_sequence(
    refine: RefineFn,
    frames: Float[Array, "N H W"],
    flows_quarter: Float[Array, "Nm1 h4 w4 2"],
    points0: Float[Array, "P 2"],
    *,
    patch_size: int = 31,
    flow_scale: int = 4,
) -> Unrolled:
    """Run the recurrence over ``frames`` (grayscale float32 in [0, 1], full resolution).

    ``flows_quarter[j-1]`` is CoarseFlowNet's flow from frame ``j-1`` to ``j`` at 1/``flow_scale``
    resolution, in 1/``flow_scale``-resolution pixels; ``points0`` are the features in frame 0.
    """
    if frames.ndim != 3:
        raise ValueError(f"refine_sequence: frames must be (N, H, W) grayscale, got {frames.shape}")
    if flows_quarter.shape[0] != frames.shape[0] - 1:
        raise ValueError(f"refine_sequence: need N-1 = {frames.shape[0] - 1} flows, got {flows_quarter.shape[0]}")
    # One recurrence: the batched one with a batch of one sequence.
    u = refine_sequences(
        refine, frames[None], flows_quarter[None], points0[None], patch_size=patch_size, flow_scale=flow_scale
    )
    return jax.tree.map(lambda a: a[0], u)


def refine_sequences(
    refine: RefineFn,
    frames: Float[Array, "B N H W"],
    flows_quarter: Float[Array, "B Nm1 h4 w4 2"],
    points0: Float[Array, "B P 2"],
    *,
    patch_size: int = 31,
    flow_scale: int = 4,
    reference: Callable[[Float[Array, "B P r r"]], Any] | None = None,
    coarse_lk: bool = False,
) -> Unrolled:
    """:func:`refine_sequence` for ``B`` sequences of one length at once; every field of the
    result is ``(B, N-1, P, ...)``.

    Same recurrence, written time-major: one scan over frames whose step cuts the patches of all
    sequences (vmapped) and calls ``refine`` once on all ``B * P`` tracks, instead of a vmap over
    sequences of per-sequence scans (whose batching rule transposes the frame tensors inside
    the loop and calls the refiner on ``P`` tracks at a time).

    ``reference`` maps the X0 patches to what ``refine`` receives as ``x0`` at every step, once
    before the scan: e.g. ``lambda x0: reference_patch(model, params, x0)``, so X0's features are
    computed once per track instead of once per frame (the same result).
    """
    if frames.ndim != 4:
        raise ValueError(f"refine_sequences: frames must be (B, N, H, W) grayscale, got {frames.shape}")
    B, N = frames.shape[:2]
    if flows_quarter.shape[:2] != (B, N - 1) or points0.shape[0] != B:
        raise ValueError(
            f"refine_sequences: need flows (B, N-1, ...) = ({B}, {N - 1}, ...) and points (B, P, 2), "
            f"got {flows_quarter.shape} and {points0.shape}"
        )
    x0, _ = jax.vmap(lambda img, p: extract_patches(img, p, patch_size))(frames[:, 0], points0)
    if reference is not None:
        x0 = reference(x0)
    H, W = frames.shape[-2:]
    m0 = jax.vmap(lambda p: patch_mask(p, H, W, patch_size))(jax.lax.stop_gradient(points0))

    # The scan runs over frame indices and slices each step's images out of the batch: scanning
    # over time-major copies of the frames made XLA:CPU transpose and copy every frame of the
    # batch twice per call (a quarter of a stage-2 training step).
    at = lambda a, j: jax.lax.dynamic_index_in_dim(a, j, axis=1, keepdims=False)  # noqa: E731

    def step(carry, j):
        p_prev, p_prevprev = carry
        y = refine_step(
            refine,
            x0,
            p_prev,
            p_prevprev,
            at(frames, j),
            at(frames, j + 1),
            at(flows_quarter, j),
            patch_size=patch_size,
            flow_scale=flow_scale,
            x0_mask=m0,
            coarse_lk=coarse_lk,
        )
        return (y.positions, jax.lax.stop_gradient(p_prev)), y

    _, ys = jax.lax.scan(step, (points0, points0), jnp.arange(N - 1))
    return jax.tree.map(lambda a: jnp.swapaxes(a, 0, 1), ys)


COARSE_LK_ITERATIONS = 8
"""Gauss-Newton iterations of the half-resolution alignment (:func:`half_resolution_lk`)."""
COARSE_LK_MIN_SHIFT_PX = 2.0
"""Smaller half-resolution corrections (full-resolution px) are left to the full-resolution
readout, which is the more precise of the two within its reach."""


def _half(img: Float[Array, "B H W"]) -> Float[Array, "B h w"]:
    """2x2 box average (odd trailing rows/columns dropped): half-resolution pixel ``u`` is centred
    on full-resolution ``2 u + 1/2``."""
    B, H, W = img.shape
    h, w = H // 2, W // 2
    return img[:, : 2 * h, : 2 * w].reshape(B, h, 2, w, 2).mean(axis=(2, 4))


def half_resolution_lk(
    img_prev: Float[Array, "B H W"],
    img_cur: Float[Array, "B H W"],
    p_prev: Float[Array, "B P 2"],
    p_coarse: Float[Array, "B P 2"],
    patch_size: int = 31,
    window: int = 21,
) -> Float[Array, "B P 2"]:
    """``p_coarse`` moved by a translation-only LK of the previous frame's patch at ``p_prev``
    into the current frame, both at half resolution (one pyramid level of OpenCV's KLT, seeded by
    the coarse flow): the full-resolution readout reaches +-(patch - window) / 2 px around its
    start, this level twice as far.  Tracks whose alignment is not accepted (too little texture on
    real pixels, cost not lowered) or whose correction is below ``COARSE_LK_MIN_SHIFT_PX`` keep
    ``p_coarse``; no gradient flows through it."""
    hp, hc = _half(img_prev), _half(img_cur)
    h, w = hp.shape[-2:]
    to_half = lambda p: (jax.lax.stop_gradient(p) - 0.5) / 2.0  # noqa: E731
    qp, qc = to_half(p_prev), to_half(p_coarse)
    cut = jax.vmap(lambda img, q: extract_patches(img, q, patch_size))
    mask = jax.vmap(lambda q: patch_mask(q, h, w, patch_size))
    B, P = p_prev.shape[:2]
    flat = lambda a: a.reshape((B * P,) + a.shape[2:])  # noqa: E731
    t, _ = cut(hp, qp)
    x, _ = cut(hc, qc)
    res = lk_align_batch(
        flat(t)[:, None],
        flat(x),
        jnp.zeros((B * P, 2), t.dtype),
        window=window,
        iterations=COARSE_LK_ITERATIONS,
        template_mask=flat(mask(qp))[:, None],
        patch_mask=flat(mask(qc)),
    )
    shift = 2.0 * res.offset.reshape(B, P, 2)
    use = res.accepted.reshape(B, P) & (jnp.linalg.norm(shift, axis=-1) >= COARSE_LK_MIN_SHIFT_PX)
    return jax.lax.stop_gradient(jnp.where(use[..., None], p_coarse + shift, p_coarse))


def refine_step(
    refine: RefineFn,
    x0: Float[Array, "B P r r"] | Any,
    p_prev: Float[Array, "B P 2"],
    p_prevprev: Float[Array, "B P 2"],
    img_prev: Float[Array, "B H W"],
    img_cur: Float[Array, "B H W"],
    flow_quarter: Float[Array, "B h4 w4 2"],
    *,
    patch_size: int = 31,
    flow_scale: int = 4,
    x0_mask: Float[Array, "B P r r"] | None = None,
    coarse_lk: bool = False,
) -> Unrolled:
    """One step ``j`` of the recurrence for ``B`` images of ``P`` tracks each; the fields of the
    result are ``(B, P, ...)`` (no time axis).

    ``refine`` also gets ``masks``, the real-pixel masks of X0 (``x0_mask``, from the track's
    first position: :func:`kltnet_jax.ops.patch_mask`; all ones if not given), X_{j-1} and X_j,
    so that the LK readout compares real pixels only at the image edge.

    ``coarse_lk``: the coarse position is first moved by :func:`half_resolution_lk` (the
    readout's reach doubles for a coarse flow that is several pixels off); ``coarse`` and
    ``f_coarse`` are then the moved position and its displacement.

    The only implementation of the step: the ``lax.scan`` of :func:`refine_sequences` (stage-2
    training, offline evaluation) and the tracker's per-frame step (online and offline) both call
    it, so they cannot drift apart.  ``p_prev`` is detached; ``refine`` is called once on all
    ``B * P`` tracks.  ``x0`` is the X0 patches or any pytree of ``(B, P, ...)`` arrays standing
    for them (a :class:`~kltnet_jax.models.ReferencePatch`); ``refine`` gets it flattened to
    ``(B * P, ...)``.
    """
    B, P = p_prev.shape[:2]
    cut = jax.vmap(lambda img, p: extract_patches(img, p, patch_size))
    sample = jax.vmap(lambda f, p: sparse_flow(f, p, scale=flow_scale))
    flat = lambda a: a.reshape((B * P,) + a.shape[2:])  # noqa: E731
    p_prev = jax.lax.stop_gradient(p_prev)
    f_coarse = sample(flow_quarter, p_prev)
    p_coarse = p_prev + f_coarse
    if coarse_lk:
        p_coarse = half_resolution_lk(img_prev, img_cur, p_prev, p_coarse, patch_size)
        f_coarse = p_coarse - p_prev
    x_prev, _ = cut(img_prev, p_prev)
    x_cur, _ = cut(img_cur, p_coarse)
    H, W = img_cur.shape[-2:]
    mask = jax.vmap(lambda p: patch_mask(p, H, W, patch_size))
    pc = jax.lax.stop_gradient(p_coarse)
    m0 = jnp.ones_like(x_prev) if x0_mask is None else x0_mask
    masks = (flat(m0), flat(mask(p_prev)), flat(mask(pc)))
    out = refine(jax.tree.map(flat, x0), flat(x_prev), flat(x_cur), flat(f_coarse), flat(p_prev - p_prevprev), masks)
    out = jax.tree.map(lambda a: a.reshape((B, P) + a.shape[1:]), out)
    p = p_coarse + out.offset
    valid = in_border(p_prev, H, W) & in_border(pc, H, W)
    inside = in_border(jax.lax.stop_gradient(p), H, W)
    return Unrolled(p, p_coarse, out.offset, out.W, out.scale, out.raw, valid, inside, out.start)
