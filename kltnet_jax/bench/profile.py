"""`kltnet bench profile`: where the time of the tracker step and of the stage-2 training step goes.

Each stage is its own jitted call (or host call) on the inputs the real step sees, timed after
warm-up; the ``share`` column (ratio) is the stage's time over the whole step measured in the same
run.  Stages compiled separately lose XLA's fusion across their boundaries, so the parts need not
sum to the whole; they say what dominates.

Tracker (640x480, 150 tracks): grayscale + FEN/CEN encoding of the new frame, the recurrent
decode (correlation pyramid + 4 updates + upsampling), the sparse part (flow sampling, patch
extraction, refiner), the device-to-host fetch of the outputs, and redetection (GFTT on the host).

Stage 2 (2 sequences x 32 tracks x 24 frames): building the batch on the host (frames, tracks,
cached flows), the forward recurrence, the loss forward, the loss forward + backward, and the
triangulation alone (forward + gradient).
"""

from __future__ import annotations

import dataclasses
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp

from ._report import QUICK_TIMING, Row, time_fn

SECTION = "profile"


def _ms(fn, quick: bool) -> float:
    return 1e3 * time_fn(fn, **(QUICK_TIMING if quick else {"repeats": 7, "min_time": 0.3}))


def _tracker_rows(quick: bool) -> list[Row]:
    from kltnet_jax.bench.tracker import _frames, _tracker
    from kltnet_jax.models import sparse_flow
    from kltnet_jax.ops import extract_patches, to_gray
    from kltnet_jax.pretrained import pad_to_multiple

    H, W, C = (240, 320, 50) if quick else (480, 640, 150)
    frames = _frames(H, W, 6)
    tracker, which = _tracker(C, True)
    state, _ = tracker.init(frames[0])
    state, _ = tracker.step(state, frames[1])
    fm, fp, rm, rp, r = (
        tracker.flow.model,
        tracker._fparams,
        tracker.refiner,
        tracker.refiner_params,
        tracker.patch_size,
    )
    frame = jax.device_put(frames[2])
    arrays = state.device_arrays
    cls = type(fm)

    def encode(fp, f):
        g = pad_to_multiple(to_gray(f), fm.config.stride)[None]
        return fm.apply(fp, g, method=cls.encode), fm.apply(fp, g, method=cls.context)

    enc = jax.jit(encode)
    f1, (h1, c1) = enc(fp, frame)
    dec = jax.jit(lambda fp, a, b, h, c: fm.apply(fp, a, b, h, c, upsample="last", method=cls.decode).flows[-1, 0])
    flow_q = dec(fp, state.feat, f1, state.hidden, state.ctx)

    def sparse(rp, flow_q, g_prev, g_cur, x0, pos, prev):
        f = sparse_flow(flow_q, pos, scale=fm.config.downsample)
        xp, _ = extract_patches(g_prev, pos, r)
        xc, _ = extract_patches(g_cur, pos + f, r)
        return rm.apply(rp, x0, xp, xc, f, pos - prev).offset

    sp = jax.jit(sparse)
    gray = to_gray(frame)
    step_args = (fp, rp, arrays, frame, tracker._scales)
    outs = tracker._step(*step_args)
    alive_h, pos_h = jax.device_get((state.alive, state.positions))
    gray_u8 = to_gray(frames[2], "uint8")
    n_free = int((~alive_h).sum()) or C // 10
    spawn_pos, spawn_mask = jax.device_put((pos_h, ~alive_h))

    stages = {
        "tracker_device_step": lambda: jax.block_until_ready(tracker._step(*step_args)),
        "tracker_encode": lambda: jax.block_until_ready(enc(fp, frame)),
        "tracker_decode": lambda: jax.block_until_ready(dec(fp, state.feat, f1, state.hidden, state.ctx)),
        "tracker_sparse_refine": lambda: jax.block_until_ready(
            sp(rp, flow_q, state.gray, gray, state.x0, state.positions, state.prev_positions)
        ),
        "tracker_fetch_outputs": lambda: jax.device_get((outs[0][7], outs[0][4], outs[0][8], outs[1])),
        "tracker_redetect_host": lambda: tracker._detect(gray_u8, pos_h, alive_h, max(n_free, 1)),
        # Starting new tracks: reference patches cut for every slot (masked), one jitted call.
        "tracker_spawn": lambda: jax.block_until_ready(
            tracker._spawn(
                state.gray,
                state.x0,
                state.origin,
                state.positions,
                state.prev_positions,
                state.alive,
                spawn_pos,
                spawn_mask,
            )
        ),
    }
    frames_rest = frames[2:]

    def whole():
        s = state
        for f in frames_rest:
            s, _ = tracker.step(s, f)

    rows = [
        Row(
            SECTION,
            "tracker_step_total",
            1e3 * time_fn(whole, repeats=3, min_time=0.0) / len(frames_rest),
            "ms",
            notes=f"tracker.step incl. redetection, {W}x{H}, {C} tracks, {which}",
        )
    ]
    for name, fn in stages.items():
        rows.append(Row(SECTION, name, _ms(fn, quick), "ms", ratio_to="tracker_step_total"))
    return rows


def _stage2_rows(quick: bool) -> list[Row]:
    from kltnet_jax import geometry
    from kltnet_jax.bench.training import _dataset
    from kltnet_jax.models import CoarseFlowConfig, init_coarse_flow, init_refiner, refine_sequence
    from kltnet_jax.pretrained import SHIPPED, FlowPredictor
    from kltnet_jax.train.refiner import RefinerTrainConfig, SequenceSource, make_loss_fn

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        data = _dataset(quick)
        cfg = RefinerTrainConfig(data=data, workdir=tmp / "wd")
        if quick:
            cfg = dataclasses.replace(cfg, seq_len=8, tracks_per_sequence=16, min_parallax_deg=0.3)
        if SHIPPED["coarse_flow"].exists():
            flow_fn = FlowPredictor.load(SHIPPED["coarse_flow"]).pair_flow
        else:
            fm, fparams = init_coarse_flow(jax.random.key(0), CoarseFlowConfig(), (64, 64))
            flow_fn = FlowPredictor(fm, fparams).pair_flow
        src = SequenceSource(cfg, flow_fn, "bench")
        src.batch(0)  # fills the flow cache (training computes it once per run)
        counter = iter(range(10**9))
        batch_ms = 1e3 * time_fn(lambda: src.batch(next(counter)), repeats=1 if quick else 3, min_time=0.0)
        batch = jax.tree.map(jnp.asarray, src.batch(0))
        model, params = init_refiner(jax.random.key(0), cfg.model_config)
        loss_fn = make_loss_fn(model, cfg)
        key = jax.random.key(0)

        fwd_recurrence = jax.jit(
            lambda p, b: jax.vmap(
                lambda s: refine_sequence(lambda *a: model.apply(p, *a), s["frames"], s["flows"], s["gt"][0]).positions
            )(b)
        )
        fwd_loss = jax.jit(lambda p, b: loss_fn(p, b, key)[0])
        grad_loss = jax.jit(jax.grad(lambda p, b: loss_fn(p, b, key)[0]))

        u = fwd_recurrence(params, batch)
        P = u.shape[2]
        x = geometry.pixel_to_normalized(u[0].swapaxes(0, 1), batch["K"][0])  # (P, N-1, 2)
        R = jnp.broadcast_to(batch["R"][0, 1:][None], (P,) + batch["R"][0, 1:].shape)
        t = jnp.broadcast_to(batch["t"][0, 1:][None], (P,) + batch["t"][0, 1:].shape)
        Wm = jnp.broadcast_to(jnp.eye(2), x.shape[:2] + (2, 2))
        n_rep = cfg.sequences_per_step

        def tri_loss(x, Wm):
            res = geometry.triangulate_result(x, R, t, Wm, iterations=cfg.tri_iterations, damping=cfg.damping)
            return geometry.triangulation_loss(x, res.point, R, t).mean()

        tri = jax.jit(jax.grad(tri_loss, argnums=(0, 1)))
        stages = {
            "stage2_batch_host": None,
            "stage2_recurrence_forward": lambda: jax.block_until_ready(fwd_recurrence(params, batch)),
            "stage2_loss_forward": lambda: jax.block_until_ready(fwd_loss(params, batch)),
            "stage2_loss_forward_backward": lambda: jax.block_until_ready(grad_loss(params, batch)),
            "stage2_triangulation_fwd_grad": lambda: [jax.block_until_ready(tri(x, Wm)) for _ in range(n_rep)],
        }
        ms = {name: batch_ms if fn is None else _ms(fn, quick) for name, fn in stages.items()}
        total = ms["stage2_loss_forward_backward"] + batch_ms
        what = f"{cfg.sequences_per_step} seqs x {cfg.tracks_per_sequence} tracks x {cfg.seq_len} frames"
        rows.append(Row(SECTION, "stage2_step_total", total, "ms", notes=f"batch building + forward/backward, {what}"))
        for name in stages:
            rows.append(Row(SECTION, name, ms[name], "ms", ratio_to="stage2_step_total"))
    return rows


def run(quick: bool = False) -> list[Row]:
    t0 = time.perf_counter()
    rows = _tracker_rows(quick) + _stage2_rows(quick)
    rows.append(Row(SECTION, "profile_wall_s", time.perf_counter() - t0, "s"))
    return rows
