"""TriPatchRefiner: the fine stage of KLTNet (paper, "Fine Sparse Triplet-Patch Refinement").

Given the fixed reference patch ``X0`` (cut at track birth around ``p0`` in ``I0``), the previous
patch ``X_{j-1}`` (around ``p_{j-1}`` in ``I_{j-1}``) and the current patch ``X_j`` (around
``p_coarse = p_{j-1} + f_coarse`` in ``I_j``), it predicts the offset ``Delta f`` such that
``p_j = p_coarse + Delta f`` and a positive-definite confidence weight ``W_j``.

Data flow (every size below is the default config)::

    X (31x31) --normalise--> FeatEnc (shared, 2 valid stride-2 3x3 convs) --> F (7x7x32, stride 4)
    cost volumes C(F0, F_{j-1}), C(F0, F_j): 4D, (7x7 reference cells) x (7x7 displacements)
    CorrEnc(volumes) --> z_corr (64);  CxtEnc(X_j) --> z_cxt (32);
    PriorEnc(f_coarse, f_prev) --> z_prior (32);  [z_corr, z_cxt, z_prior] -->
        FlowDec --> offset (2, full-resolution pixels);  ConfDec --> raw (s~, alpha~, beta~) --> W

The two-patch ablation (``patches="two"``) drops ``X0`` and uses one volume C(F_{j-1}, F_j); the
weight ablations replace ``W`` by ``s I`` or ``I``.  All units are full-resolution pixels.
"""

from __future__ import annotations

import dataclasses
from typing import Literal, NamedTuple, cast

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from kltnet_jax.geometry import isotropic_weight_matrix, sqrtm_psd_2x2, weight_matrix, weight_scale
from kltnet_jax.ops import LKResult, conv2d_valid, conv2d_valid_1ch, lk_align_batch


@dataclasses.dataclass(frozen=True)
class RefinerConfig:
    """Architecture of :class:`TriPatchRefiner`; the ablation variants are fields, not copies."""

    patch_size: int = 31
    """Side ``r`` of the square patches X0, X_{j-1}, X_j (odd; the paper uses 31)."""

    patches: Literal["triplet", "two"] = "triplet"
    """``"triplet"``: volumes (F0, F_{j-1}) and (F0, F_j) (the paper).  ``"two"``: the ablation
    without the reference patch, one volume (F_{j-1}, F_j); X0 is accepted and ignored."""

    weights: Literal["anisotropic", "isotropic", "none"] = "anisotropic"
    """``"anisotropic"``: W = s R_alpha diag(beta, 1-beta) R_alpha^T (the paper);
    ``"isotropic"``: W = s I from s~ alone; ``"none"``: W = I (raw is still returned)."""

    feat_channels: tuple[int, ...] = (16, 16)
    """Channels of FeatEnc's stride-2 VALID 3x3 convolutions (31 -> 15 -> 7 for two layers).
    VALID padding keeps the patch centre exactly on a feature cell (cell 3 of 7)."""

    corr_radius: int = 3
    """Displacement radius of the cost volume, in feature cells (stride 4 px with two layers):
    the volume is (7x7 reference cells) x ((2r+1)^2 displacements), +-12 px for r = 3."""

    corr_channels: int = 32
    """Channels of CorrEnc's convolutions over the reference-cell grid."""

    cxt_channels: tuple[int, ...] = (8, 16)
    """Channels of CxtEnc's stride-2 VALID 3x3 convolutions over X_j."""

    z_corr: int = 64
    """Size of the correlation code z_corr (paper: 64)."""

    z_cxt: int = 32
    """Size of the context code z_cxt (paper: 32)."""

    z_prior: int = 32
    """Size of the motion-prior code z_prior (paper: 32)."""

    hidden: int = 128
    """Width of the hidden layer of FlowDec and ConfDec."""

    prior_scale: float = 8.0
    """Pixels per unit of the flow priors fed to PriorEnc (keeps inputs O(1) for typical motion)."""

    offset_scale: float = 4.0
    """Pixels per unit of FlowDec's output, so the last layer works at O(1) for few-pixel offsets."""

    norm_eps: float = 1e-2
    """Contrast floor of the per-patch normalisation, in intensity units ([0, 1] images): patches
    are divided by sqrt(var + norm_eps^2), so a flat patch maps to ~0 instead of amplified noise."""

    # Readout.  The paper's is FlowDec's single-shot regression (lk_iterations = 0), which has no
    # exact zero for aligned patches; the LK variant polishes its offset by Gauss-Newton on the
    # photometric error against a template patch (kltnet_jax.ops.lk_align), which has one.
    lk_iterations: int = 0
    """Lucas-Kanade iterations after FlowDec (0: the paper's readout, no polishing)."""

    lk_template: Literal["previous", "reference", "previous+reference", "joint"] = "previous"
    """Template of the LK polish: X_{j-1} (frame to frame, as KLT), X_0 (the fixed reference
    patch: no drift, but its appearance ages), first X_{j-1} then X_0 from that result, or both
    at once (``joint``: the summed error of the two, an optimum between theirs)."""

    lk_window: int = 21
    """Side of the compared central window (odd, <= patch_size - 2; KLT in VINS-Mono: 21)."""

    lk_sigma: float = 0.0
    """Gaussian window weighting, px (0: uniform, as OpenCV's LK)."""

    lk_min_eig: float = 1e-3
    """Texture test (minimum Hessian eigenvalue per window pixel, normalised intensities):
    below it the learned offset is kept."""

    lk_adjoint: Literal["unrolled", "implicit"] = "unrolled"
    """How gradients pass through the LK readout in training (``kltnet_jax.ops.lk_align_batch``):
    through its iterations, or by the implicit function theorem at the converged alignment.
    Same values; owns no parameters."""

    lk_weights: Literal["learned", "hessian", "corrected_hessian"] = "learned"
    """Where W comes from.  ``learned``: ConfDec (per ``weights``; the paper).  ``hessian`` (needs
    ``lk_iterations > 0``): the information matrix of the LK estimate itself, ``W ~ lk_weight_gain *
    H / (cost + lk_cost_floor)``, ``H`` the Gauss-Newton Hessian of the last alignment (summed over
    its templates, less the noise energy of the template's gradients: ``lk_information``) and
    ``cost`` its mean squared residual at the answer, an estimate of the residual variance: the
    Cramer-Rao form ``Sigma^-1 = J^T J / sigma^2``.  Anisotropic by construction (an edge
    constrains only its normal), small where the patch has little texture or the aligned patches
    still differ.  Owns no parameters; ConfDec is then unused.  ``scale`` is ``tr W``, as for the
    learned anisotropic W (so the tracker's min-scale test then reads the Hessian too; see
    ``lk_scale``).  ``corrected_hessian``: that Hessian W with a learned correction,
    ``W = W_H^1/2 C W_H^1/2``, ``C = 2 W(s, alpha, beta)`` from ConfDec (needs ``weights="anisotropic"``):
    ConfDec's zero-initialised head gives ``C = I``, so training starts at the Hessian W and can
    rescale and reshape it per observation; ``scale`` is ``tr W``."""

    conf_lk: bool = False
    """Condition ConfDec on the LK readout's result (needs ``lk_iterations > 0``): the normalised
    Hessian, the residual cost at the start and at the answer, the LK's move away from FlowDec's
    offset, acceptance, and the aligned residual pooled to 3x3 cells per template.  They enter
    ConfDec's hidden layer through their own zero-initialised layer (``ConfDec_lk``), so a refiner
    trained without them starts from its own outputs.  The features are detached: W is predicted
    for the alignment, the alignment is not moved to look confident."""

    lk_scale: Literal["weights", "learned"] = "weights"
    """Where ``scale`` comes from with ``lk_weights="hessian"``.  ``weights``: ``tr W`` of the
    Hessian W.  ``learned``: ConfDec's scale, as without the Hessian W, so the tracker drops exactly
    the observations it drops with ``lk_weights="learned"`` (same tracks, only W differs: the
    controlled comparison of the two W).  Ignored with ``lk_weights="learned"``."""

    lk_weight_gain: float = 1.0
    """Multiplier of the Hessian W: calibrated so its median trace on training tracks equals the
    weights file's ``median_scale`` (``kltnet_jax.train.refiner.calibrate_lk_weight_gain``); then the
    tracker's division by that median gives a median observation the same W as the learned one."""

    lk_cost_floor: float = 5e-3
    """Added to the LK cost (normalised intensities^2) in the Hessian W: aligned patches have a
    residual near zero, which would make W unbounded."""

    conv_grad: Literal["canonical", "xla"] = "canonical"
    """How the strided 3x3 convolutions (FeatEnc/CxtEnc after the stem, CorrEnc_pool) are
    differentiated: ``canonical`` (``kltnet_jax.ops.conv2d_valid``: gradients written as plain
    NHWC/HWIO convolutions, which XLA:CPU keeps on its fast kernel inside ``lax.scan``) or ``xla``
    (``lax.conv_general_dilated`` with JAX's own transpose rules, what ``flax.linen.Conv`` does).
    ``canonical`` also recomputes the conv stacks and the correlation in the backward pass instead
    of storing them (``_recomputed``), so ``xla`` is the original program throughout, kept for
    comparison (``kltnet bench training``).  Same parameters, same values."""


class RefinerOutput(NamedTuple):
    """What :class:`TriPatchRefiner` returns; every field has the input's batch shape in front."""

    offset: Float[Array, "*batch 2"]
    """Delta f in full-resolution pixels (x, y): the refined position is p_coarse + offset."""
    raw: Float[Array, "*batch 3"]
    """ConfDec's raw outputs (s~, alpha~, beta~), for losses and logging."""
    W: Float[Array, "*batch 2 2"]
    """Symmetric positive-definite confidence weight (per ``RefinerConfig.weights``)."""
    scale: Float[Array, "*batch"]
    """s = (1 + |s~|)^sign(s~); 1 when ``weights="none"``.  The tracker thresholds s / median(s)."""
    start: Float[Array, "*batch 2"] | None = None
    """FlowDec's own offset, where the LK readout started (None without the LK readout): training
    supervises it too, since the converged alignment barely depends on its start."""


class ReferencePatch(NamedTuple):
    """X0 with its FeatEnc features.  X0 is fixed for a track's whole life, so its features can be
    computed once (:func:`reference_patch`) instead of at every frame; :class:`TriPatchRefiner`
    takes either this or the bare patch as ``x0``, with the same result."""

    patch: Float[Array, "*batch r r"]
    feats: Float[Array, "*batch n n C"] | None
    """FeatEnc(normalise(X0)); ``None`` for refiners that do not correlate against X0."""


def reference_patch(model: nn.Module, params, x0: Float[Array, "*batch r r"]) -> ReferencePatch:
    """``x0`` with its FeatEnc features under ``params`` (the full variables of ``model``), for
    every call of the refiner on the same tracks (a stage-2 clip, a track's life in the tracker).

    Differentiable in ``params``.  For a two-patch refiner, or a model that is not a
    :class:`TriPatchRefiner`, the features are ``None`` and the refiner works as with the bare
    patch."""
    if not isinstance(model, TriPatchRefiner) or model.config.patches != "triplet":
        return ReferencePatch(x0, None)
    cfg = model.config
    r = cfg.patch_size
    if x0.shape[-2:] != (r, r):
        raise ValueError(f"reference_patch: x0 must be (*batch, {r}, {r}), got {x0.shape}")
    flat = normalise_patch(x0.reshape((-1, r, r)), cfg.norm_eps)[..., None]
    stack = _ConvStack(cfg.feat_channels, conv_grad=cfg.conv_grad)
    # No mutable collections, so apply returns the module's output alone (not an (out, state) pair).
    feats = cast(Array, stack.apply({"params": params["params"]["FeatEnc"]}, flat))
    return ReferencePatch(x0, feats.reshape(x0.shape[:-2] + feats.shape[1:]))


def patch_contrast(x: Float[Array, "*batch r r"], eps: float) -> Float[Array, "*batch"]:
    """``sqrt(var(x) + eps^2)``: the patch's standard deviation, floored smoothly at ``eps`` so the
    value and its gradient stay finite on a flat patch (plain ``std`` has an infinite slope at 0)."""
    return jnp.sqrt(jnp.var(x, axis=(-2, -1)) + eps * eps)


def normalise_patch(x: Float[Array, "*batch r r"], eps: float) -> Float[Array, "*batch r r"]:
    """Zero mean, unit contrast per patch: invariance to gain and bias between frames (KLT's
    photometric model), which the correlation would otherwise have to learn.  A flat patch maps
    to zeros rather than amplified noise."""
    mean = jnp.mean(x, axis=(-2, -1), keepdims=True)
    return (x - mean) / patch_contrast(x, eps)[..., None, None]


def _displacement_index(n: int, radius: int) -> np.ndarray:
    """Static gather map from an all-pairs (n*n, n*n) volume to (n*n, (2r+1)^2) displacements.

    Entry ``[u, d]`` is the flat index of target cell ``u + d``; displacements that leave the grid
    point at index ``n*n`` (a zero column appended before the gather), so they read as zero.
    """
    cells = np.stack(np.meshgrid(np.arange(n), np.arange(n), indexing="ij"), -1).reshape(-1, 2)
    r = np.arange(-radius, radius + 1)
    disp = np.stack(np.meshgrid(r, r, indexing="ij"), -1).reshape(-1, 2)
    tgt = cells[:, None, :] + disp[None, :, :]
    inside = np.all((tgt >= 0) & (tgt < n), axis=-1)
    flat = tgt[..., 0] * n + tgt[..., 1]
    return np.where(inside, flat, n * n).astype(np.int32)


def cost_volume(f_ref: Float[Array, "B n n C"], f_tgt: Float[Array, "B n n C"], radius: int) -> Float[Array, "B n n D"]:
    """4D cost volume: for every reference cell u and displacement d in {-r..r}^2 the scaled dot
    product <f_ref(u), f_tgt(u + d)> / sqrt(C) (zero where u + d leaves the grid).

    Computed as one all-pairs batched matmul (49 x 49 cells: cheap) and a static gather into
    displacement form, so CorrEnc sees translation-equivariant channels (channel = displacement).
    """
    B, n, _, C = f_ref.shape
    a = f_ref.reshape(B, n * n, C)
    b = f_tgt.reshape(B, n * n, C)
    allpairs = jnp.einsum("buc,bvc->buv", a, b) / jnp.sqrt(jnp.asarray(C, a.dtype))
    allpairs = jnp.concatenate([allpairs, jnp.zeros((B, n * n, 1), a.dtype)], axis=-1)
    index = _displacement_index(n, radius)
    vol = jnp.take_along_axis(allpairs, jnp.asarray(index)[None], axis=-1)
    return vol.reshape(B, n, n, index.shape[-1])


def _recomputed(target, cfg: RefinerConfig):
    """``target`` (a Module class, or a function of a module) recomputed in the backward pass
    instead of stored: the conv stacks' and the correlation's intermediates are cheap to
    recompute and large to keep.  Inside stage 2's ``lax.scan`` every stored intermediate is a
    stacked residual (N-1 frames x tracks) that XLA:CPU zero-fills and writes once per step; this
    halves the step's temporaries (173 -> 81 MB) and takes ~10% off it.  Forward values and
    parameters are unchanged.  ``prevent_cse=False``: the scan already keeps XLA from merging the
    recomputation into the forward pass (JAX's advice for checkpoints inside scans).  Only with
    ``conv_grad="canonical"``: ``"xla"`` stays the original program."""
    return nn.remat(target, prevent_cse=False) if cfg.conv_grad == "canonical" else target


class _StemConv(nn.Module):
    """3x3 stride-2 VALID convolution of a one-channel image, as nine shifted multiply-adds
    (:func:`kltnet_jax.ops.conv2d_valid_1ch`).

    Same parameters and result as ``nn.Conv(features, (3, 3), strides=2, padding="VALID")``; XLA's
    CPU convolution is several times slower than this when there is a single input channel.
    ``grad="canonical"`` takes the kernel gradient as one matmul, ``"xla"`` as JAX's derivative of
    the multiply-adds (the original program).
    """

    features: int
    grad: str = "canonical"

    @nn.compact
    def __call__(self, x: Float[Array, "N h w 1"]) -> Float[Array, "N h2 w2 C"]:
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (3, 3, 1, self.features))
        bias = self.param("bias", nn.initializers.zeros, (self.features,))
        if self.grad not in ("canonical", "xla"):
            raise ValueError(f"conv_grad must be 'canonical' or 'xla', got {self.grad!r}")
        return conv2d_valid_1ch(x, kernel, bias, 2, "matmul" if self.grad == "canonical" else "autodiff")


class _StridedConv(nn.Module):
    """``nn.Conv(features, (3, 3), strides=stride, padding="VALID")`` with the same parameters
    (names, shapes, initialisers, hence the same values at init), computed by
    :func:`kltnet_jax.ops.conv2d_valid` when ``grad == "canonical"``."""

    features: int
    stride: int = 2
    grad: str = "canonical"

    @nn.compact
    def __call__(self, x):
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (3, 3, x.shape[-1], self.features))
        bias = self.param("bias", nn.initializers.zeros, (self.features,))
        if self.grad == "xla":
            y = jax.lax.conv_general_dilated(
                x, kernel, (self.stride, self.stride), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC")
            )
        elif self.grad == "canonical":
            y = conv2d_valid(x, kernel, self.stride)
        else:
            raise ValueError(f"conv_grad must be 'canonical' or 'xla', got {self.grad!r}")
        return y + bias.reshape((1,) * (y.ndim - 1) + (-1,))


class _ConvStack(nn.Module):
    """Stride-2 VALID 3x3 convolutions of a one-channel patch, ReLU between them (and after the
    last one if ``final_relu``).  Each layer maps a side n to (n - 3) // 2 + 1: 31 -> 15 -> 7."""

    channels: tuple[int, ...]
    final_relu: bool = False
    conv_grad: str = "canonical"

    @nn.compact
    def __call__(self, x):
        for i, c in enumerate(self.channels):
            if i == 0:
                x = _StemConv(c, self.conv_grad, name="conv0")(x)
            else:
                x = _StridedConv(c, 2, self.conv_grad, name=f"conv{i}")(x)
            if i + 1 < len(self.channels) or self.final_relu:
                x = nn.relu(x)
        return x


class TriPatchRefiner(nn.Module):
    """The paper's TriPatchRefiner (see the module docstring for the data flow).

    ``apply(params, x0, x_prev, x_cur, f_coarse, f_prev)`` with patches ``(*batch, r, r)`` float32
    in [0, 1] (as cut by :func:`kltnet_jax.ops.extract_patches`) and flows ``(*batch, 2)`` in
    full-resolution pixels: ``f_coarse`` is CoarseFlowNet's sparse flow at p_{j-1}, ``f_prev`` is
    ``p_{j-1} - p_{j-2}``.  ``*batch`` is ``()`` for one track or ``(B,)`` for B tracks.  ``x0``
    may be a :class:`ReferencePatch` (X0 with its features from :func:`reference_patch`), which
    saves a third of FeatEnc when the same tracks are refined again.
    """

    config: RefinerConfig = RefinerConfig()

    @nn.compact
    def __call__(
        self,
        x0: Float[Array, "*batch r r"] | ReferencePatch,
        x_prev: Float[Array, "*batch r r"],
        x_cur: Float[Array, "*batch r r"],
        f_coarse: Float[Array, "*batch 2"],
        f_prev: Float[Array, "*batch 2"],
        masks: tuple[Float[Array, "*batch r r"], Float[Array, "*batch r r"], Float[Array, "*batch r r"]] | None = None,
    ) -> RefinerOutput:
        cfg = self.config
        r = cfg.patch_size
        f0_given = None
        if isinstance(x0, ReferencePatch):
            x0, f0_given = x0
        batch = x_cur.shape[:-2]
        if x_cur.shape[-2:] != (r, r) or x0.shape != x_cur.shape or x_prev.shape != x_cur.shape:
            raise ValueError(
                f"TriPatchRefiner: patches must all be (*batch, {r}, {r}), got "
                f"{x0.shape}, {x_prev.shape}, {x_cur.shape}"
            )
        if f_coarse.shape != batch + (2,) or f_prev.shape != batch + (2,):
            raise ValueError(f"TriPatchRefiner: flows must be {batch + (2,)}, got {f_coarse.shape}, {f_prev.shape}")
        # One flat batch inside; per-example and batched calls share one code path.
        x0, x_prev, x_cur, f_coarse, f_prev = (
            a.reshape((-1,) + a.shape[len(batch) :]) for a in (x0, x_prev, x_cur, f_coarse, f_prev)
        )
        if masks is not None:
            if len(masks) != 3 or any(m.shape != batch + (r, r) for m in masks):
                raise ValueError(f"TriPatchRefiner: masks must be three (*batch, {r}, {r}) arrays (X0, X_j-1, X_j)")
            m0, m_prev, m_cur = (m.reshape((-1, r, r)) for m in masks)
            masks = (m0, m_prev, m_cur)
        B = x_cur.shape[0]

        # FeatEnc is shared: one pass over the stacked patches (one conv call, better batching).
        # X0's features may come precomputed (ReferencePatch): X0 is fixed for the track.
        given = f0_given is not None and cfg.patches == "triplet"
        stack = (x0, x_prev, x_cur) if cfg.patches == "triplet" and not given else (x_prev, x_cur)
        xs = normalise_patch(jnp.concatenate(stack, axis=0), cfg.norm_eps)[..., None]
        feats = _recomputed(_ConvStack, cfg)(cfg.feat_channels, conv_grad=cfg.conv_grad, name="FeatEnc")(xs)
        feats = jnp.split(feats, len(stack), axis=0)
        if given:
            assert f0_given is not None  # given implies it
            f0 = f0_given.reshape((B,) + f0_given.shape[-3:])
            if f0.shape[1:] != feats[0].shape[1:]:
                raise ValueError(
                    f"TriPatchRefiner: reference features must be (*batch, "
                    f"{', '.join(map(str, feats[0].shape[1:]))}), got {f0_given.shape}"
                )
            fp, fc = feats
        elif cfg.patches == "triplet":
            f0, fp, fc = feats
        else:
            fp, fc = feats
        pairs = ((f0, fp), (f0, fc)) if cfg.patches == "triplet" else ((fp, fc),)

        def corr_mix(mdl, pairs):
            vol = jnp.concatenate([cost_volume(a, b, cfg.corr_radius) for a, b in pairs], axis=-1)
            return nn.relu(nn.Dense(cfg.corr_channels, name="CorrEnc_mix", parent=mdl)(vol))

        # CorrEnc: a 1x1 conv (Dense on the last axis) mixes the displacements of each reference
        # cell, then a stride-2 conv pools the 7x7 reference grid (where in the patch the evidence
        # comes from still matters: the flatten keeps the 3x3 layout).
        h = _recomputed(corr_mix, cfg)(self, pairs)
        h = nn.relu(_StridedConv(cfg.corr_channels, 2, cfg.conv_grad, name="CorrEnc_pool")(h))
        z_corr = nn.relu(nn.Dense(cfg.z_corr, name="CorrEnc_out")(h.reshape(B, -1)))

        # CxtEnc sees X_j normalised, plus its log contrast: texture strength is what tells the
        # confidence head whether the patch can be localised at all.
        xc = xs[-B:]  # normalise(X_j), already FeatEnc's last block
        c = _recomputed(_ConvStack, cfg)(cfg.cxt_channels, final_relu=True, conv_grad=cfg.conv_grad, name="CxtEnc")(xc)
        log_std = jnp.log(patch_contrast(x_cur, cfg.norm_eps))[:, None]
        z_cxt = nn.relu(nn.Dense(cfg.z_cxt, name="CxtEnc_out")(jnp.concatenate([c.reshape(B, -1), log_std], -1)))

        prior = jnp.concatenate([f_coarse, f_prev], axis=-1) / cfg.prior_scale
        z_prior = nn.relu(
            nn.Dense(cfg.z_prior, name="PriorEnc_out")(nn.relu(nn.Dense(cfg.z_prior, name="PriorEnc_in")(prior)))
        )

        z = jnp.concatenate([z_corr, z_cxt, z_prior], axis=-1)
        hf = nn.relu(nn.Dense(cfg.hidden, name="FlowDec_hidden")(z))
        # Zero-initialised heads: an untrained refiner keeps the coarse position and predicts the
        # same W for every track (s = 1: I/2 anisotropic, I isotropic), a neutral start.
        offset = cfg.offset_scale * nn.Dense(2, kernel_init=nn.initializers.zeros, name="FlowDec_out")(hf)
        if cfg.lk_weights not in ("learned", "hessian", "corrected_hessian"):
            raise ValueError(
                f"unknown lk_weights {cfg.lk_weights!r}; choose 'learned', 'hessian' or 'corrected_hessian'"
            )
        if cfg.lk_weights != "learned" and cfg.lk_iterations <= 0:
            raise ValueError(f"lk_weights={cfg.lk_weights!r} needs the LK readout (lk_iterations > 0)")
        if cfg.lk_weights == "corrected_hessian" and cfg.weights != "anisotropic":
            raise ValueError("lk_weights='corrected_hessian' needs weights='anisotropic' (its correction is a full W)")
        if cfg.conf_lk and cfg.lk_iterations <= 0:
            raise ValueError("conf_lk needs the LK readout (lk_iterations > 0)")
        if cfg.lk_scale not in ("weights", "learned"):
            raise ValueError(f"unknown lk_scale {cfg.lk_scale!r}; choose 'weights' or 'learned'")
        if cfg.lk_iterations > 0:
            learned_offset = offset
            offset, lk, n_templates = lk_readout(cfg, x0, x_prev, x_cur, offset, masks)
        h_conf = nn.Dense(cfg.hidden, name="ConfDec_hidden")(z)
        if cfg.conf_lk:
            feats = jax.lax.stop_gradient(lk_features(lk, n_templates, offset - learned_offset, cfg.prior_scale))
            h_conf = h_conf + nn.Dense(cfg.hidden, kernel_init=nn.initializers.zeros, name="ConfDec_lk")(feats)
        hc = nn.relu(h_conf)
        raw = nn.Dense(3, kernel_init=nn.initializers.zeros, name="ConfDec_out")(hc)

        if cfg.weights == "anisotropic":
            W = weight_matrix(raw)
            scale = weight_scale(raw[:, 0])
        elif cfg.weights == "isotropic":
            W = isotropic_weight_matrix(raw[:, 0])
            scale = weight_scale(raw[:, 0])
        else:
            W = jnp.broadcast_to(jnp.eye(2, dtype=raw.dtype), (B, 2, 2))
            scale = jnp.ones((B,), raw.dtype)
        if cfg.lk_weights == "hessian":
            W = lk_information(lk, n_templates, cfg.lk_weight_gain, cfg.lk_cost_floor)
            if cfg.lk_scale == "weights":
                scale = W[:, 0, 0] + W[:, 1, 1]
        elif cfg.lk_weights == "corrected_hessian":
            root = sqrtm_psd_2x2(lk_information(lk, n_templates, cfg.lk_weight_gain, cfg.lk_cost_floor))
            W = root @ (2.0 * W) @ root
            W = 0.5 * (W + jnp.swapaxes(W, -1, -2))
            scale = W[:, 0, 0] + W[:, 1, 1]

        out = RefinerOutput(offset, raw, W, scale, learned_offset if cfg.lk_iterations > 0 else None)
        return jax.tree.map(lambda a: a.reshape(batch + a.shape[1:]), out)


def lk_readout(
    cfg: RefinerConfig,
    x0: Float[Array, "B r r"],
    x_prev: Float[Array, "B r r"],
    x_cur: Float[Array, "B r r"],
    offset: Float[Array, "B 2"],
    masks: tuple[Float[Array, "B r r"], Float[Array, "B r r"], Float[Array, "B r r"]] | None = None,
) -> tuple[Float[Array, "B 2"], LKResult, int]:
    """FlowDec's offset polished by Lucas-Kanade against ``cfg.lk_template`` (px, per track), and
    the result of the last alignment and its number of templates (its Hessian and cost feed
    ``lk_weights="hessian"``).  ``masks`` (X0, X_{j-1}, X_j; 1 for a real pixel, 0 for the
    replicated border) keep the alignment to real pixels near the image edge."""

    def align(t, x, o, tm, pm):
        return lk_align_batch(
            t,
            x,
            o,
            window=cfg.lk_window,
            iterations=cfg.lk_iterations,
            sigma=cfg.lk_sigma,
            min_eig=cfg.lk_min_eig,
            eps=cfg.norm_eps,
            template_mask=tm,
            patch_mask=pm,
            adjoint=cfg.lk_adjoint,
        )

    m0, m_prev, m_cur = (None, None, None) if masks is None else masks
    pair = lambda a, b: None if a is None else jnp.stack([a, b], axis=1)  # noqa: E731
    one = lambda a: None if a is None else a[:, None]  # noqa: E731
    templates = {
        "previous": ((x_prev[:, None], one(m_prev)),),
        "reference": ((x0[:, None], one(m0)),),
        "previous+reference": ((x_prev[:, None], one(m_prev)), (x0[:, None], one(m0))),
        "joint": ((jnp.stack([x_prev, x0], axis=1), pair(m_prev, m0)),),
    }
    if cfg.lk_template not in templates:
        raise ValueError(f"unknown lk_template {cfg.lk_template!r}; choose from {sorted(templates)}")
    for t, tm in templates[cfg.lk_template]:
        res = align(t, x_cur, offset, tm, m_cur)
        offset = res.offset
    return offset, res, t.shape[1]


def lk_features(lk: LKResult, templates: int, lk_move: Float[Array, "B 2"], prior_scale: float) -> Float[Array, "B F"]:
    """What ConfDec sees of the LK readout (``RefinerConfig.conf_lk``), each O(1): log diagonal and
    correlation of the per-template Hessian, log residual cost at the answer, its log drop from the
    start, acceptance, the LK's move from FlowDec's offset (``lk_move``, in units of ``prior_scale``
    px), and the log mean squared aligned residual in 3x3 cells of the window, per template."""
    floor = 1e-4
    H = lk.hessian / templates
    hxx, hyy, hxy = H[:, 0, 0], H[:, 1, 1], H[:, 0, 1]
    corr = hxy / jnp.sqrt(hxx * hyy + floor * floor)
    log_cost = jnp.log(lk.cost + floor)
    drop = jnp.log(lk.initial_cost + floor) - log_cost
    B, k, w, _ = lk.residual.shape
    cell = w // 3
    sq = lk.residual[:, :, : 3 * cell, : 3 * cell] ** 2
    pooled = sq.reshape(B, k, 3, cell, 3, cell).mean(axis=(3, 5)).reshape(B, 9 * k)
    scalars = [jnp.log(hxx + floor), jnp.log(hyy + floor), corr, log_cost, drop, lk.accepted.astype(H.dtype)]
    return jnp.concatenate(
        [jnp.stack(scalars, -1), lk_move / prior_scale, jnp.log(pooled + floor)],
        axis=-1,
    )


def lk_information(lk: LKResult, templates: int, gain: float, cost_floor: float) -> Float[Array, "B 2 2"]:
    """``gain * (H - b I) / (cost + cost_floor)``: the LK estimate's information matrix up to one
    scale, ``H`` summed over the alignment's ``templates``.

    ``H`` is built from the gradients of a noisy template, whose noise adds ``b = templates * cost
    / 4`` per axis on average (a central difference of noise of variance ``cost / 2``, half the
    residual variance of two noisy patches): left in, pure noise would look like texture.  The
    eigenvalues of ``H - b I`` are floored at ``1e-6 tr H``, so W stays positive definite on a flat
    patch or a pure edge, as the back ends' information matrices must be."""
    H = 0.5 * (lk.hessian + jnp.swapaxes(lk.hessian, -1, -2))
    a, c, d = H[:, 0, 0], H[:, 0, 1], H[:, 1, 1]
    m = 0.5 * (a + d)
    r2 = 0.25 * (a - d) ** 2 + c * c
    r = jnp.where(r2 > 0, jnp.sqrt(jnp.where(r2 > 0, r2, 1.0)), 0.0)  # finite gradient at r = 0
    floor = 1e-6 * (a + d) + jnp.finfo(H.dtype).tiny
    b = 0.25 * templates * lk.cost
    hi, lo = jnp.maximum(m + r - b, floor), jnp.maximum(m - r - b, floor)
    # Same eigenvectors, shifted and floored eigenvalues: H' = (hi + lo)/2 I + (hi - lo)/(2r) (H - m I).
    safe_r = jnp.where(r > 0, r, 1.0)
    k = jnp.where(r > 0, 0.5 * (hi - lo) / safe_r, 0.0)
    eye = jnp.broadcast_to(jnp.eye(2, dtype=H.dtype), H.shape)
    Hd = (0.5 * (hi + lo))[:, None, None] * eye + k[:, None, None] * (H - m[:, None, None] * eye)
    return (gain / (lk.cost + cost_floor))[:, None, None] * Hd


def init_refiner(key: jax.Array, config: RefinerConfig = RefinerConfig()) -> tuple[TriPatchRefiner, dict]:
    """The module and its parameters (a deterministic function of ``key``), from one dummy track.

    The initial weights are drawn with XLA's RngBitGenerator (an ``unsafe_rbg`` key seeded from
    ``key``'s data) and ``model.init`` is jitted: with threefry keys, compiling the ~20 random draws
    takes ~10 s on this CPU, eager ``init`` twice that; this takes about a second.
    """
    if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    data = jnp.asarray(key).reshape(-1).astype(jnp.uint32)  # also accepts legacy uint32 keys
    init_key = jax.random.wrap_key_data(jnp.resize(data, (4,)), impl="unsafe_rbg")
    model = TriPatchRefiner(config)
    r = config.patch_size
    x = jnp.zeros((1, r, r), jnp.float32)
    f = jnp.zeros((1, 2), jnp.float32)
    return model, jax.jit(model.init)(init_key, x, x, x, f, f)
