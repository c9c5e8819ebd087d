"""`kltnet bench flow`: CoarseFlowNet speed at 640x480 (jit, after warm-up), per stage.

Rows: ms per frame pair (both frames encoded), ms per pair in tracker mode (the first frame's
features and context reused from the previous step, so one ``encode`` + one ``context`` per new
frame), the stages separately (feature encode, context, correlation pyramid, update iterations,
final upsampling), and the parameter count.  Stage timings are separate jitted calls, so their sum
is a little above the fused whole.  ``quick`` uses 320x240 and fewer repeats (smoke runs only).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from kltnet_jax.bench._report import Row, time_fn
from kltnet_jax.models import CoarseFlowConfig, CoarseFlowNet, count_params
from kltnet_jax.models._coarse_flow import convex_upsample
from kltnet_jax.ops import correlation_pyramid

SECTION = "flow"


def run(quick: bool = False) -> list[Row]:
    H, W = (240, 320) if quick else (480, 640)
    reps, min_time = (3, 0.05) if quick else (7, 0.3)
    cfg = CoarseFlowConfig()
    model = CoarseFlowNet(cfg)
    key1, key2 = jax.random.split(jax.random.key(0))
    img1 = jax.random.uniform(key1, (1, H, W), jnp.float32)
    img2 = jax.random.uniform(key2, (1, H, W), jnp.float32)
    params = model.init(jax.random.key(1), img1[:, :64, :64], img2[:, :64, :64])
    n_params = count_params(params)
    size = f"{W}x{H}, batch 1, gray"

    def t(fn, *args):
        jitted = jax.jit(fn)
        return 1e3 * time_fn(lambda: jax.block_until_ready(jitted(*args)), repeats=reps, min_time=min_time)

    pair = lambda p, a, b: model.apply(p, a, b, upsample="last").flows
    encode = lambda p, a: model.apply(p, a, method=CoarseFlowNet.encode)
    context = lambda p, a: model.apply(p, a, method=CoarseFlowNet.context)
    decode = lambda p, f1, f2, h, c: model.apply(p, f1, f2, h, c, upsample="last", method=CoarseFlowNet.decode).flows

    def tracker_step(p, f1, h1, c1, b):
        # New frame: encode + context once (its context serves the next pair), then decode.
        f2 = model.apply(p, b, method=CoarseFlowNet.encode)
        h2, c2 = model.apply(p, b, method=CoarseFlowNet.context)
        return decode(p, f1, f2, h1, c1), f2, h2, c2

    f1, f2 = jax.jit(encode)(params, img1), jax.jit(encode)(params, img2)
    h1, c1 = jax.jit(context)(params, img1)
    corr = lambda a, b: jax.vmap(lambda x, y: correlation_pyramid(x, y, levels=cfg.levels, radius=cfg.radius))(a, b)

    # The update iterations alone: decode minus (correlation + final upsampling), measured by
    # running decode with the pyramid precomputed is not possible through the public API, so the
    # iterations are timed as decode - correlation - upsampling (noted in the row).
    u = cfg.upsample
    hh, ww = f1.shape[1], f1.shape[2]
    flow16 = jnp.zeros((1, hh, ww, 2 + cfg.mol_channels), jnp.float32)
    mask = jnp.zeros((1, hh, ww, 9 * u * u), jnp.float32)

    ms_pair = t(pair, params, img1, img2)
    ms_track = t(tracker_step, params, f1, h1, c1, img2)
    ms_enc = t(encode, params, img1)
    ms_ctx = t(context, params, img1)
    ms_dec = t(decode, params, f1, f2, h1, c1)
    ms_corr = t(corr, f1, f2)
    ms_up = t(lambda x, m: convex_upsample(x, m, u), flow16, mask)
    ms_iter = max(ms_dec - ms_corr - ms_up, 0.0)
    return [
        Row(SECTION, "pair_ms", ms_pair, "ms", notes=f"{size}; encode x2 + context + decode, {cfg.iterations} iterations"),
        Row(SECTION, "tracker_pair_ms", ms_track, "ms", ratio_to="pair_ms", notes="first frame's features/context reused"),
        Row(SECTION, "stage_encode_ms", ms_enc, "ms", ratio_to="pair_ms", notes="FEN, one frame (incl. gray + 1/4 area downscale)"),
        Row(SECTION, "stage_context_ms", ms_ctx, "ms", ratio_to="pair_ms", notes="CEN, one frame"),
        Row(SECTION, "stage_correlation_ms", ms_corr, "ms", ratio_to="pair_ms", notes=f"{cfg.levels}-level all-pairs pyramid"),
        Row(SECTION, "stage_iterations_ms", ms_iter, "ms", ratio_to="pair_ms", notes=f"{cfg.iterations} x (lookup + update); = decode - correlation - upsampling"),
        Row(SECTION, "stage_upsample_ms", ms_up, "ms", ratio_to="pair_ms", notes="convex upsampling 1/16 -> 1/4, last iteration only"),
        Row(SECTION, "stage_decode_ms", ms_dec, "ms", ratio_to="pair_ms", notes="correlation + iterations + upsampling"),
        Row(SECTION, "params", float(n_params), "count", notes=f"CoarseFlowConfig() defaults"),
    ]
