"""`kltnet bench tracker`: online tracker ms per frame at 640x480 with 150 tracks (coarse flow +
patch refinement + bookkeeping, jit, after warm-up) beside OpenCV KLT (VINS-Mono settings) on the
same frames, plus the refiner alone for 150 tracks.

Frames come from a data_gen sequence (a textured scene with real motion), so GFTT finds a full set
of features.  Weights: the shipped ones when present, otherwise randomly initialised networks
(speed does not depend on the values; the row notes say which).  Redetection runs every frame, as
the online API does; the "no redetect" row isolates the device step.
"""

from __future__ import annotations

import time

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from kltnet_jax.bench._report import Row

SECTION = "tracker"


def _tracker(capacity: int, redetect: bool):
    from kltnet_jax.models import CoarseFlowConfig, RefinerConfig, init_coarse_flow, init_refiner
    from kltnet_jax.pretrained import SHIPPED, FlowPredictor
    from kltnet_jax.tracker import Tracker, TrackerConfig

    cfg = TrackerConfig(capacity=capacity, redetect=redetect)
    if SHIPPED["coarse_flow"].exists() and SHIPPED["refiner"].exists():
        return Tracker.pretrained(config=cfg), "shipped weights"
    fm, fp = init_coarse_flow(jax.random.key(0), CoarseFlowConfig(), (64, 64))
    rm, rp = init_refiner(jax.random.key(1), RefinerConfig())
    return Tracker(FlowPredictor(fm, fp), rm, rp, 1.0, cfg), "random weights"


def _frames(H: int, W: int, T: int) -> np.ndarray:
    import data_gen as dg

    cfg = dg.preset("train", frames=T, width=W, height=H).sequence
    return dg.generate_sequence(cfg, seed=1234).frames


def _time_online(tracker, frames) -> float:
    state, _ = tracker.init(frames[0])
    state, out = tracker.step(state, frames[1])  # compile
    jax.block_until_ready(state.positions)
    t0 = time.perf_counter()
    for f in frames[2:]:
        state, out = tracker.step(state, f)
    return 1e3 * (time.perf_counter() - t0) / (len(frames) - 2)


def _time_klt(frames, n: int) -> float:
    gray = [cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in frames]
    p = cv2.goodFeaturesToTrack(gray[0], n, 0.01, 30).astype(np.float32)
    lk = dict(winSize=(21, 21), maxLevel=3, criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01))
    t0 = time.perf_counter()
    for a, b in zip(gray[1:-1], gray[2:]):
        p1, st, _ = cv2.calcOpticalFlowPyrLK(a, b, p, None, **lk)
        p = p1
    return 1e3 * (time.perf_counter() - t0) / (len(frames) - 2)


def run(quick: bool = False) -> list[Row]:
    H, W, T, C = (240, 320, 6, 50) if quick else (480, 640, 40, 150)
    frames = _frames(H, W, T)
    rows = []
    klt = _time_klt(frames, C)
    rows.append(Row(SECTION, "opencv_klt_ms_per_frame", klt, "ms", notes=f"{W}x{H}, up to {C} GFTT features, 21x21, 3 levels"))
    for redetect in (True, False):
        tracker, which = _tracker(C, redetect)
        ms = _time_online(tracker, frames)
        name = "kltnet_ms_per_frame" + ("" if redetect else "_no_redetect")
        rows.append(Row(SECTION, name, ms, "ms", ratio_to="opencv_klt_ms_per_frame", notes=f"{W}x{H}, capacity {C}, {which}"))
    rows.append(Row(SECTION, "kltnet_frames_per_s", 1e3 / rows[1].value, "frames/s", notes="with redetection"))

    # The refiner alone for C tracks.
    from kltnet_jax.bench._report import time_fn

    import dataclasses

    model, params, r = tracker.refiner, tracker.refiner_params, tracker.patch_size
    x = jnp.asarray(np.random.default_rng(0).uniform(size=(C, r, r)).astype(np.float32))
    f = jnp.zeros((C, 2), jnp.float32)
    # The tracker's readout, then the paper's (no LK polish) on the same weights and inputs.
    paper = type(model)(dataclasses.replace(model.config, lk_iterations=0))
    for name, m in (("refiner_ms", model), ("refiner_paper_readout_ms", paper)):
        fn = jax.jit(lambda p, a, m=m: m.apply(p, a, a, a, f, f).offset)
        ms = 1e3 * time_fn(lambda: jax.block_until_ready(fn(params, x)), repeats=3 if quick else 7)
        lk = m.config.lk_iterations
        rows.append(Row(SECTION, name, ms, "ms", ratio_to=None if name == "refiner_ms" else "refiner_ms",
                        notes=f"{C} tracks, forward, " + (f"LK readout {lk} it. ({m.config.lk_template})" if lk else "FlowDec readout")))
    return rows
