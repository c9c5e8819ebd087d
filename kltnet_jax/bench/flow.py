"""`kltnet bench flow`: CoarseFlowNet speed at 640x480 (jit, after warm-up), per stage.

Rows: ms per frame pair (both frames encoded), ms per pair in tracker mode (the first frame's
features and context reused from the previous step, so one ``encode`` + one ``context`` per new
frame), each stage as its own jitted call (feature encode, context, correlation pyramid, one
lookup, one update step, the iterations = ``iterations`` x (lookup + update), final upsampling),
and the parameter count.  Values are medians (``time_fn``); on a shared machine the ``*_min`` rows
(best single call) are the better estimate of the unloaded cost.  ``quick`` uses 320x240 and fewer
repeats (smoke runs only).
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp

from kltnet_jax.bench._report import QUICK_TIMING, Row, time_fn
from kltnet_jax.models import CoarseFlowConfig, CoarseFlowNet, convex_upsample, count_params
from kltnet_jax.ops import correlation_pyramid, lookup_pyramid

SECTION = "flow"


def _min_ms(fn, n: int) -> float:
    """Best of ``n`` single calls (after the warm-up ``time_fn`` already did), in ms."""
    best = float("inf")
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return 1e3 * best


def run(quick: bool = False) -> list[Row]:
    H, W = (240, 320) if quick else (480, 640)
    reps, min_time, n_min = (QUICK_TIMING["repeats"], QUICK_TIMING["min_time"], 1) if quick else (7, 0.3, 30)
    cfg = CoarseFlowConfig()
    model = CoarseFlowNet(cfg)
    key1, key2 = jax.random.split(jax.random.key(0))
    img1 = jax.random.uniform(key1, (1, H, W), jnp.float32)
    img2 = jax.random.uniform(key2, (1, H, W), jnp.float32)
    params = model.init(jax.random.key(1), img1[:, :64, :64], img2[:, :64, :64])
    n_params = count_params(params)
    size = f"{W}x{H}, batch 1, gray"
    mins: dict[str, float] = {}

    def t(name, fn, *args):
        jitted = jax.jit(fn)
        call = lambda: jax.block_until_ready(jitted(*args))
        ms = 1e3 * time_fn(call, repeats=reps, min_time=min_time)
        mins[name] = _min_ms(call, n_min)
        return ms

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
    B, hh, ww, _ = f1.shape
    r = cfg.radius
    corr = lambda a, b: jax.vmap(
        lambda x, y: correlation_pyramid(x, y, levels=cfg.levels, radius=r, compute_dtype=cfg.corr_dtype)
    )(a, b)
    pyr = jax.jit(corr)(f1, f2)
    ys, xs = jnp.meshgrid(jnp.arange(hh, dtype=jnp.float32), jnp.arange(ww, dtype=jnp.float32), indexing="ij")
    coords = jnp.stack([xs, ys], -1)[None] + 0.3
    lookup = lambda pz, c: jax.vmap(lambda q, d: lookup_pyramid(q, d, radius=r))(pz, c)
    window = jax.jit(lookup)(pyr, coords)
    flow = jnp.zeros((B, hh, ww, 2), jnp.float32)
    ctx_proj = model.apply(params, c1, method=lambda m, c: m.ctx_proj(c))
    update = lambda p, h, cp, w, f: model.apply(p, h, cp, w, f, method=lambda m, *a: m.update(*a, with_mask=False))
    u = cfg.upsample
    up_in = jnp.zeros((B, hh, ww, 2 + cfg.mol_channels), jnp.float32)
    mask = jnp.zeros((B, hh, ww, 9 * u * u), jnp.float32)

    ms_pair = t("pair", pair, params, img1, img2)
    ms_track = t("tracker", tracker_step, params, f1, h1, c1, img2)
    ms_enc = t("encode", encode, params, img1)
    ms_ctx = t("context", context, params, img1)
    ms_dec = t("decode", decode, params, f1, f2, h1, c1)
    ms_corr = t("corr", corr, f1, f2)
    ms_look = t("lookup", lookup, pyr, coords)
    ms_upd = t("update", update, params, h1, ctx_proj, window, flow)
    ms_up = t("upsample", lambda x, m: convex_upsample(x, m, u), up_in, mask)
    n = cfg.iterations
    m = lambda k: f"best single call {mins[k]:.2f} ms"
    return [
        Row(
            SECTION,
            "pair_ms",
            ms_pair,
            "ms",
            notes=f"{size}; encode x2 + context + decode ({n} iterations); {m('pair')}",
        ),
        Row(
            SECTION,
            "tracker_pair_ms",
            ms_track,
            "ms",
            ratio_to="pair_ms",
            notes=f"new frame's encode + context, decode with reused first frame; {m('tracker')}",
        ),
        Row(SECTION, "pair_ms_min", mins["pair"], "ms", notes="best single call (least disturbed by other load)"),
        Row(SECTION, "tracker_pair_ms_min", mins["tracker"], "ms", ratio_to="pair_ms_min", notes="best single call"),
        Row(
            SECTION,
            "stage_encode_ms",
            ms_enc,
            "ms",
            ratio_to="pair_ms",
            notes=f"FEN, one frame (gray, 1/4 area downscale); {m('encode')}",
        ),
        Row(SECTION, "stage_context_ms", ms_ctx, "ms", ratio_to="pair_ms", notes=f"CEN, one frame; {m('context')}"),
        Row(
            SECTION,
            "stage_correlation_ms",
            ms_corr,
            "ms",
            ratio_to="pair_ms",
            notes=f"{cfg.levels}-level all-pairs pyramid, {hh}x{ww} cells; {m('corr')}",
        ),
        Row(
            SECTION,
            "stage_lookup_ms",
            ms_look,
            "ms",
            ratio_to="pair_ms",
            notes=f"one lookup, {cfg.levels} x (2*{r}+1)^2 window; {m('lookup')}",
        ),
        Row(
            SECTION,
            "stage_update_ms",
            ms_upd,
            "ms",
            ratio_to="pair_ms",
            notes=f"one update step without mask head; {m('update')}",
        ),
        Row(
            SECTION,
            "stage_iterations_ms",
            n * (ms_look + ms_upd),
            "ms",
            ratio_to="pair_ms",
            notes=f"{n} x (lookup + update), from the two rows above",
        ),
        Row(
            SECTION,
            "stage_upsample_ms",
            ms_up,
            "ms",
            ratio_to="pair_ms",
            notes=f"convex upsampling 1/16 -> 1/4 (last iteration only); {m('upsample')}",
        ),
        Row(
            SECTION,
            "stage_decode_ms",
            ms_dec,
            "ms",
            ratio_to="pair_ms",
            notes=f"correlation + iterations + upsampling, fused; {m('decode')}",
        ),
        Row(SECTION, "params", float(n_params), "count", notes="CoarseFlowConfig() defaults"),
    ]
