"""CoarseFlowNet: the coarse stage of KLTNet (paper, "Coarse Dense Flow Initialization", Fig. 2b).

A lightweight SEA-RAFT-style dense flow network run at 1/4 of the input resolution.  Data flow
(defaults; ``H x W`` is the full input resolution, e.g. 480 x 640)::

    I (B,H,W[,3]) in [0,1] --gray, 4x4 area mean--> (B,H/4,W/4,1)
      FEN: 3x3/s2 -> 3x3 -> 3x3/s2 -> residual block -> 1x1   --> features (B,H/16,W/16,128)
           (per-pixel LayerNorm after each conv, ``norm="layer"``)
      CEN (on I_{j-1}): same layout, narrower, own weights    --> hidden (tanh), context (relu)
    correlation pyramid of f(I_{j-1}) against f(I_j) pooled at strides 1 and 2 (ops._correlation)
    4 x [detach flow, look up (2r+1)^2 window per level, soft-argmax of each window,
         1x1 motion encoder, depthwise-separable (dw 7x7 + 1x1) mixing, GRU-style gates on the
         hidden state, heads: flow delta (+ learned gain x soft-argmax) + Mixture-of-Laplace
         params + upsampling mask]
    convex upsampling 1/16 -> 1/4 (softmax over the 3x3 neighbourhood, flow scaled by 4)

Units: the outputs ``flows`` are at 1/4 resolution **in 1/4-resolution pixels**; the internal
1/16 flow is in 1/16-resolution pixels.  :func:`sparse_flow` converts to full-resolution pixels.

Tracker use: every frame's ``encode`` and ``context`` are computed once (``apply(...,
method=CoarseFlowNet.encode)``) and reused when that frame becomes the next pair's first frame;
``decode`` then only builds the correlation pyramid and runs the iterations.

Designed for XLA CPU: depthwise convolutions are shifted multiply-adds (``ops.depthwise_conv2d``),
the recurrent state is narrow (64), channel mixing is 1x1 (a matmul), the context's share of the
first 1x1 layer is computed once per pair, and the upsampling mask can be computed only for the
last iteration at inference (``upsample="last"``).
"""

from __future__ import annotations

import dataclasses
from typing import Literal, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from kltnet_jax.ops import bilinear_sample, correlation_pyramid, depthwise_conv2d, lookup_pyramid


@dataclasses.dataclass(frozen=True)
class CoarseFlowConfig:
    """Architecture of :class:`CoarseFlowNet`."""

    feature_dim: int = 128
    """Channels of the FEN features used for correlation (paper: 128)."""

    encoder_channels: tuple[int, int] = (32, 64)
    """FEN widths at 1/8 and 1/16 of the full resolution (stride 2 and 4 on the 1/4 input)."""

    encoder_blocks: int = 1
    """Residual 3x3 blocks at 1/16 in FEN and CEN."""

    context_channels: tuple[int, int] = (16, 48)
    """CEN widths at 1/8 and 1/16 of the full resolution (narrower than FEN: CEN runs once per
    frame in the tracker too, and its output is only 2 x 64 channels)."""

    hidden_dim: int = 64
    """Channels of the recurrent hidden state (initialised by CEN, tanh)."""

    context_dim: int = 64
    """Channels of the context features injected at every iteration (CEN, relu)."""

    motion_dim: int = 64
    """Channels of the encoded correlation window (a 1x1 layer over levels * (2r+1)^2 values)."""

    flow_dim: int = 16
    """Channels of the encoded flow (a 1x1 layer; the raw flow is passed along beside it)."""

    radius: int = 4
    """Correlation lookup radius r: a (2r+1)^2 window per level (paper/RAFT: 4)."""

    levels: int = 2
    """Correlation pyramid levels: f(I_j) pooled at strides 1, 2, ... (paper: 2)."""

    iterations: int = 4
    """Recurrent update iterations (paper: 4)."""

    dw_kernel: int = 7
    """Kernel size of the depthwise convolution in the recurrent update (odd)."""

    mixer_blocks: int = 1
    """Depthwise-separable (dw kxk -> 1x1) residual blocks per update before the gates."""

    head_dim: int = 64
    """Hidden width of the flow / MoL head and of the upsampling-mask head."""

    downsample: int = 4
    """Input downscale (area interpolation) before FEN/CEN; flows are output at this scale."""

    upsample: int = 4
    """Convex upsampling factor from the feature grid to the output grid (1/16 -> 1/4)."""

    corr_dtype: Literal["float32", "bfloat16"] = "bfloat16"
    """Input type of the correlation matmul (accumulated in float32).  bfloat16 halves its cost on
    CPUs with AMX/AVX512-BF16 (the dev machine) for ~1e-3 relative error in the volume; on other
    CPUs XLA emulates it (slower than float32), and ``KLTNET_JAX_BF16_MATMUL=auto`` runs it there
    as a float32 matmul of bfloat16-rounded inputs, the same numbers to float32 summation order
    (``ops._correlation``)."""

    norm: Literal["none", "layer", "group"] = "layer"
    """Normalisation after every FEN/CEN convolution (before the ReLU): "layer" = per-pixel
    LayerNorm over channels (independent of the image size), "group" = GroupNorm with 8 groups
    (statistics over the image, like RAFT's instance norm).  No BatchNorm (DESIGN)."""

    soft_argmax: bool = True
    """Also read each level's correlation window as a soft-argmax (the softmax-weighted mean
    offset, learned temperature, in level-0 feature pixels): fed to the motion encoder and added
    to the flow delta with a learned per-level gain.  A parameter-free path from the correlation to
    the flow that gives FEN a direct matching gradient from the first step (the plain RAFT update
    needs thousands of steps to start reading the correlation; see train.flow)."""

    soft_argmax_gain: float = 0.1
    """Initial per-level gain of the soft-argmax term in the flow delta (learned)."""

    head_init_scale: float = 0.01
    """Variance scale of the flow/MoL output layer's initialisation (small: the first steps start
    from "no motion, 50/50")."""

    mol_channels: int = 3
    """Mixture-of-Laplace outputs per pixel: [logit of the b=1 component, logit of the wide
    component, raw log b of the wide component] (the loss fixes/clamps log b; see losses.mol_loss)."""

    @property
    def stride(self) -> int:
        """Full-resolution pixels per feature cell (16 by default); H and W must be multiples."""
        return self.downsample * self.upsample


class CoarseFlowOutput(NamedTuple):
    """What :meth:`CoarseFlowNet.decode` returns (``n`` = iterations, or 1 with upsample="last")."""

    flows: Float[Array, "n B h4 w4 2"]
    """Per-iteration flow at 1/4 resolution, in 1/4-resolution pixels (x, y)."""

    mol: Float[Array, "n B h4 w4 3"]
    """Per-iteration raw Mixture-of-Laplace parameters at 1/4 resolution (see ``mol_channels``)."""

    flow_coarse: Float[Array, "B h16 w16 2"]
    """Final flow on the feature grid, in 1/16-resolution pixels (e.g. to warm-start a next pair)."""


def to_model_input(image: Float[Array, "B H W *C"], config: CoarseFlowConfig) -> Float[Array, "B h w 1"]:
    """Full-resolution grayscale or RGB in [0, 1] -> 1/``downsample`` grayscale in [-1, 1].

    Area interpolation = the mean of each ``downsample x downsample`` block.  H and W must be
    multiples of ``config.stride`` (16 by default; 640x480 -> 40x30 features): pad or crop first.
    """
    if image.ndim == 4:
        if image.shape[-1] == 3:
            image = image @ jnp.asarray([0.299, 0.587, 0.114], image.dtype)
        elif image.shape[-1] == 1:
            image = image[..., 0]
        else:
            raise ValueError(f"CoarseFlowNet: expected 1 or 3 channels, got shape {image.shape}")
    if image.ndim != 3:
        raise ValueError(f"CoarseFlowNet: expected (B,H,W) or (B,H,W,3), got shape {image.shape}")
    B, H, W = image.shape
    s = config.stride
    if H % s or W % s:
        raise ValueError(f"CoarseFlowNet: H and W must be multiples of {s}, got {H}x{W}; pad or crop")
    d = config.downsample
    small = image.reshape(B, H // d, d, W // d, d).mean(axis=(2, 4))
    # bfloat16 stays bfloat16 (mixed-precision training casts the inputs); all else is float32.
    dtype = jnp.bfloat16 if image.dtype == jnp.bfloat16 else jnp.float32
    return (2.0 * small - 1.0)[..., None].astype(dtype)


def _scaled_init(scale: float):
    return nn.initializers.variance_scaling(scale, "fan_in", "normal")


class _Encoder(nn.Module):
    """3x3/s2 -> 3x3 -> 3x3/s2 -> residual blocks -> 1x1: stride 4 on the 1/4 input (1/16 overall).
    ``norm``: "layer" (per-pixel LayerNorm over channels), "group" (GroupNorm, 8 groups) or "none",
    after each conv before its ReLU; never BatchNorm (pure functions; DESIGN)."""

    channels: tuple[int, int]
    blocks: int
    out_dim: int
    norm: str = "none"

    def _norm(self, x):
        if self.norm == "layer":
            return nn.LayerNorm()(x)
        if self.norm == "group":
            return nn.GroupNorm(num_groups=8)(x)
        return x

    @nn.compact
    def __call__(self, x: Float[Array, "B h w 1"]) -> Float[Array, "B h4 w4 C"]:
        c0, c1 = self.channels
        x = nn.relu(self._norm(nn.Conv(c0, (3, 3), strides=2, padding="SAME")(x)))
        x = nn.relu(self._norm(nn.Conv(c0, (3, 3), padding="SAME")(x)))
        x = nn.relu(self._norm(nn.Conv(c1, (3, 3), strides=2, padding="SAME")(x)))
        for _ in range(self.blocks):
            y = nn.relu(self._norm(nn.Conv(c1, (3, 3), padding="SAME")(x)))
            # Small init of the residual branch: each block starts near the identity.
            y = nn.Conv(c1, (3, 3), padding="SAME", kernel_init=_scaled_init(0.1))(y)
            x = nn.relu(x + y)
        return nn.Dense(self.out_dim)(x)


class _DepthwiseConv(nn.Module):
    """Depthwise kxk conv as shifted multiply-adds (fast on XLA CPU; see ops._conv)."""

    kernel: int

    @nn.compact
    def __call__(self, x: Float[Array, "B h w C"]) -> Float[Array, "B h w C"]:
        C = x.shape[-1]
        init = nn.initializers.variance_scaling(1.0, "fan_in", "normal", in_axis=(0, 1), out_axis=())
        k = self.param("kernel", init, (self.kernel, self.kernel, C))
        b = self.param("bias", nn.initializers.zeros, (C,))
        return depthwise_conv2d(x, k, b)


class _Update(nn.Module):
    """One recurrent step: motion encoder, depthwise-separable mixing, GRU-style gates, heads."""

    config: CoarseFlowConfig

    @nn.compact
    def __call__(self, hidden, ctx_proj, corr, flow, *, with_mask: bool):
        cfg = self.config
        # Motion encoder (1x1 layers: matmuls are what XLA CPU does fastest); the spatial mixing
        # happens in the depthwise conv below.  First 1x1 over [hidden, context, motion]: the
        # context part (ctx_proj) is computed once per pair by the caller, it is the same every step.
        c = nn.relu(nn.Dense(cfg.motion_dim, name="corr_in")(corr))
        f = nn.relu(nn.Dense(cfg.flow_dim, name="flow_in")(flow))
        extra = [flow]
        if cfg.soft_argmax:
            sa = _soft_argmax(self, corr, cfg)  # (B h w levels*2), level-0 feature px
            extra.append(sa)
        x = nn.Dense(cfg.hidden_dim, name="mix_in")(jnp.concatenate([hidden, c, f] + extra, -1))
        x = nn.gelu(x + ctx_proj)
        for i in range(cfg.mixer_blocks):
            y = _DepthwiseConv(cfg.dw_kernel, name=f"dw{i}")(x)
            x = x + nn.Dense(cfg.hidden_dim, name=f"pw{i}")(nn.gelu(y))
        zq = nn.Dense(2 * cfg.hidden_dim, name="gates")(x)
        z = nn.sigmoid(zq[..., : cfg.hidden_dim])
        q = jnp.tanh(zq[..., cfg.hidden_dim :])
        hidden = (1 - z) * hidden + z * q
        # Heads: flow delta (1/16 px) and Mixture-of-Laplace params from a shared hidden layer.
        g = nn.relu(nn.Dense(cfg.head_dim, name="head")(_DepthwiseConv(3, name="head_dw")(hidden)))
        # Near-zero initial deltas and MoL logits: the first steps start from "no motion, 50/50".
        out = nn.Dense(2 + cfg.mol_channels, name="head_out", kernel_init=_scaled_init(cfg.head_init_scale))(g)
        delta, mol = out[..., :2], out[..., 2:]
        if cfg.soft_argmax:
            gain = self.param("sa_gain", nn.initializers.constant(cfg.soft_argmax_gain), (cfg.levels,))
            delta = delta + jnp.einsum("...lc,l->...c", sa.reshape(sa.shape[:-1] + (cfg.levels, 2)), gain)
        mask = None
        if with_mask:
            u = cfg.upsample
            mh = nn.relu(nn.Dense(cfg.head_dim, name="mask_hidden")(hidden))
            # RAFT scales the mask logits by 0.25 to keep the initial softmax near uniform.
            mask = 0.25 * nn.Dense(9 * u * u, name="mask_out")(mh)
        return hidden, delta, mol, mask


def _soft_argmax(module: nn.Module, corr, cfg: CoarseFlowConfig):
    """Per level: softmax(t_l * corr window) -> expected (dx, dy) offset, in level-0 feature pixels."""
    r = cfg.radius
    k = 2 * r + 1
    d = np.arange(-r, r + 1, dtype=np.float32)
    # Window channel (dy + r) * k + (dx + r) -> its offset (dx, dy), times the level's stride.
    off = np.stack(np.meshgrid(d, d, indexing="xy"), -1).reshape(k * k, 2)
    log_t = module.param("sa_log_temp", nn.initializers.zeros, (cfg.levels,))
    lead = (1,) * (corr.ndim - 1)  # explicit broadcast shapes (the tests forbid rank promotion)
    c = corr.reshape(corr.shape[:-1] + (cfg.levels, k * k)) * jnp.exp(log_t).reshape(lead + (cfg.levels, 1))
    # softmax(c) @ off as one matmul of the unnormalised weights against [off, 1] (numerators and
    # normaliser at once): on XLA:CPU this replaces softmax's sum reduction and two small matmuls
    # (0.17-0.21 vs 0.26-0.38 ms per update at 640x480).  The max shift changes no value or
    # gradient (softmax is shift-invariant), so it carries none.
    e = jnp.exp(c - jax.lax.stop_gradient(jnp.max(c, axis=-1, keepdims=True)))
    ones = np.ones((k * k, 1), np.float32)
    outs = []
    for lvl in range(cfg.levels):
        r_ = e[..., lvl, :] @ jnp.asarray(np.concatenate([off * 2.0**lvl, ones], -1))  # (..., 3)
        outs.append(r_[..., :2] / r_[..., 2:])
    return jnp.concatenate(outs, -1)


def convex_upsample(
    x: Float[Array, "B h w C"], mask: Float[Array, "B h w K"], factor: int
) -> Float[Array, "B hf wf C"]:
    """Upsample ``x`` by ``factor``: each output pixel is a convex combination (softmax of ``mask``
    over 9 weights) of the 3x3 neighbourhood of its coarse cell.  Neighbours beyond the border are
    edge-replicated (RAFT zero-pads, which shrinks flow at the border), so a constant field stays
    constant.  Scale flow by ``factor`` separately (it changes units)."""
    B, h, w, C = x.shape
    f = factor
    m = jax.nn.softmax(mask.reshape(B, h, w, 9, f, f), axis=3)
    xp = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)), mode="edge")
    nb = jnp.stack([xp[:, i : i + h, j : j + w] for i in range(3) for j in range(3)], axis=3)  # B h w 9 C
    up = jnp.einsum("bhwkij,bhwkc->bhiwjc", m, nb)
    return up.reshape(B, h * f, w * f, C)


class CoarseFlowNet(nn.Module):
    """Dense flow I_{j-1} -> I_j at 1/4 resolution.  See the module docstring for the data flow.

    Calls (``params = model.init(key, img1, img2)``; images ``(B,H,W)`` or ``(B,H,W,3)``, float32 in
    [0, 1], full resolution, H and W multiples of 16)::

        out = model.apply(params, img1, img2)                                # CoarseFlowOutput
        feat = model.apply(params, img, method=CoarseFlowNet.encode)         # (B,H/16,W/16,128)
        hid, ctx = model.apply(params, img, method=CoarseFlowNet.context)    # (B,H/16,W/16,64) x2
        out = model.apply(params, feat1, feat2, hid1, ctx1, method=CoarseFlowNet.decode)
    """

    config: CoarseFlowConfig = CoarseFlowConfig()

    def setup(self):
        cfg = self.config
        self.fen = _Encoder(cfg.encoder_channels, cfg.encoder_blocks, cfg.feature_dim, cfg.norm)
        self.cen = _Encoder(cfg.context_channels, cfg.encoder_blocks, cfg.hidden_dim + cfg.context_dim, cfg.norm)
        self.ctx_proj = nn.Dense(cfg.hidden_dim, use_bias=False)
        self.update = _Update(cfg)

    def encode(self, image: Float[Array, "B H W *C"]) -> Float[Array, "B h16 w16 F"]:
        """FEN features of one frame (compute once per frame; reuse for both pairs it is in)."""
        return self.fen(to_model_input(image, self.config))

    def context(
        self, image: Float[Array, "B H W *C"]
    ) -> tuple[Float[Array, "B h16 w16 D"], Float[Array, "B h16 w16 E"]]:
        """CEN on the first frame of a pair: (initial hidden state (tanh), context (relu))."""
        x = self.cen(to_model_input(image, self.config))
        hd = self.config.hidden_dim
        return jnp.tanh(x[..., :hd]), nn.relu(x[..., hd:])

    def decode(
        self,
        feat1: Float[Array, "B h w F"],
        feat2: Float[Array, "B h w F"],
        hidden: Float[Array, "B h w D"],
        ctx: Float[Array, "B h w E"],
        *,
        upsample: Literal["all", "last"] = "all",
        flow_init: Float[Array, "B h w 2"] | None = None,
    ) -> CoarseFlowOutput:
        """Correlation pyramid + recurrent iterations + convex upsampling.

        ``upsample="all"`` (training) upsamples every iteration's flow; ``"last"`` (inference) only
        the final one, skipping the mask head of earlier iterations.  ``flow_init`` is on the feature
        grid in 1/16-resolution pixels (default zero).
        """
        cfg = self.config
        B, h, w, _ = feat1.shape
        pyramid = jax.vmap(
            lambda a, b: correlation_pyramid(a, b, levels=cfg.levels, radius=cfg.radius, compute_dtype=cfg.corr_dtype)
        )(feat1, feat2)
        lookup = jax.vmap(lambda p, c: lookup_pyramid(p, c, radius=cfg.radius))
        ys, xs = jnp.meshgrid(jnp.arange(h, dtype=jnp.float32), jnp.arange(w, dtype=jnp.float32), indexing="ij")
        grid = jnp.broadcast_to(jnp.stack([xs, ys], -1), (B, h, w, 2))
        flow = jnp.zeros((B, h, w, 2), jnp.float32) if flow_init is None else flow_init
        ctx_proj = self.ctx_proj(ctx)
        u = cfg.upsample
        flows, mols = [], []
        for it in range(cfg.iterations):
            last = it == cfg.iterations - 1
            flow = jax.lax.stop_gradient(flow)  # RAFT: no gradient through earlier iterations' flow
            corr = lookup(pyramid, grid + flow)
            with_mask = upsample == "all" or last
            hidden, delta, mol, mask = self.update(hidden, ctx_proj, corr, flow, with_mask=with_mask)
            flow = flow + delta
            if with_mask:
                up = convex_upsample(jnp.concatenate([u * flow, mol], -1), mask, u)
                flows.append(up[..., :2])
                mols.append(up[..., 2:])
        return CoarseFlowOutput(jnp.stack(flows), jnp.stack(mols), flow)

    def __call__(
        self,
        image1: Float[Array, "B H W *C"],
        image2: Float[Array, "B H W *C"],
        *,
        upsample: Literal["all", "last"] = "all",
    ) -> CoarseFlowOutput:
        """Flow from ``image1`` (I_{j-1}) to ``image2`` (I_j); see :meth:`decode` for the output."""
        feat1, feat2 = self.encode(image1), self.encode(image2)
        hidden, ctx = self.context(image1)
        return self.decode(feat1, feat2, hidden, ctx, upsample=upsample)


def init_coarse_flow(
    key: jax.Array, config: CoarseFlowConfig = CoarseFlowConfig(), image_shape: tuple[int, int] = (64, 64)
) -> tuple[CoarseFlowNet, dict]:
    """The module and its parameters, initialised on one dummy grayscale pair of ``image_shape``.

    ``model.init`` is jitted: eagerly it dispatches (and, in a fresh process, compiles) some
    hundreds of single operations, 11 s against 3 s on the project's 2-core CPU.  The values are
    those of eager initialisation up to float rounding (measured: at most 1.5e-8)."""
    model = CoarseFlowNet(config)
    x = jnp.zeros((1, *image_shape), jnp.float32)
    return model, jax.jit(model.init)(key, x, x)


def count_params(params) -> int:
    """Number of scalar parameters in a pytree."""
    return int(sum(np.prod(p.shape) for p in jax.tree_util.tree_leaves(params)))


def sparse_flow(
    flow_quarter: Float[Array, "h4 w4 2"],
    points: Float[Array, "P 2"],
    *,
    scale: int = 4,
) -> Float[Array, "P 2"]:
    """Flow at full-resolution ``points`` (x, y), returned in **full-resolution pixels**.

    ``flow_quarter`` is one pair's flow at 1/``scale`` resolution in 1/``scale``-resolution pixels.
    With pixel centres at integers, a full-resolution position ``x`` sits at ``(x + 0.5) / scale -
    0.5`` on the coarse grid; the sampled flow is multiplied by ``scale``.  Points beyond the outer
    coarse pixel centres take the border value (edge mode).
    """
    q = (points + 0.5) / scale - 0.5
    v, _ = bilinear_sample(flow_quarter, q, mode="edge")
    return v * scale
