"""`kltnet bench tracker`: the tracker the way users compare trackers.

- Warm ms/frame and frames/s (the median of interleaved rounds, :data:`ROUNDS`) of the online
  tracker (coarse flow + patch refinement + bookkeeping + GFTT redetection every frame) at 640x480 for
  25/50/100/150 tracks (the paper's track-count
  figure), beside OpenCV KLT (VINS-Mono settings, with the same redetection) on the same frames in
  the same run; the online tracker without redetection and the offline ``track`` at 150.
- First-call latency in a fresh process (``Tracker.pretrained()`` + ``init`` + one ``step``):
  cold (empty compilation cache) and warm (the cache the cold run filled), and the peak resident
  memory of that process.
- The refiner alone for 150 tracks, with the shipped LK readout and with the paper's.

Frames come from a data_gen sequence (a textured scene with real motion), so GFTT finds a full set
of features.  Weights: the shipped ones when present, otherwise randomly initialised networks
(speed does not depend on the values; the row notes say which).
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import time

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from kltnet_jax.bench._report import QUICK_TIMING, Row, time_fn
from kltnet_jax.ops import to_gray

SECTION = "tracker"
TRACK_COUNTS = (25, 50, 100, 150)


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


def _time_offline(tracker, frames, n: int) -> float:
    gray = to_gray(frames[0], "uint8")
    margin = tracker.patch_size // 2 + 1
    mask = np.zeros_like(gray)
    mask[margin:-margin, margin:-margin] = 255
    p0 = cv2.goodFeaturesToTrack(gray, n, 0.01, 30, mask=mask).reshape(-1, 2)
    tracker.track(frames[:3], p0)  # compile (any length: one program)
    t0 = time.perf_counter()
    tracker.track(frames, p0)
    return 1e3 * (time.perf_counter() - t0) / (len(frames) - 1)


def _time_klt(frames, n: int, min_distance: int = 30) -> float:
    """OpenCV pyramidal LK with VINS-Mono's front-end loop (``eval.baselines.KltFrontEnd``:
    track, drop lost points, refill to ``n`` with GFTT away from the survivors) on grayscale
    frames; ms per frame after the first."""
    from kltnet_jax.eval.baselines import KltFrontEnd

    gray = [to_gray(f, "uint8") for f in frames]
    fe = KltFrontEnd(n, min_distance=min_distance, forward_backward=False, border=0.0)
    state, _ = fe.init(gray[0])
    t0 = time.perf_counter()
    for g in gray[1:]:
        state, _ = fe.step(state, g)
    return 1e3 * (time.perf_counter() - t0) / (len(frames) - 1)


_FIRST_CALL = r"""
import json, resource, sys, time
t0 = time.perf_counter()
import numpy as np
from kltnet_jax._compile_cache import compile_counts, enable_compilation_cache
enable_compilation_cache()
compile_counts()
from kltnet_jax.tracker import Tracker, TrackerConfig
frames = np.load(sys.argv[1])
t_import = time.perf_counter() - t0
tracker = Tracker.pretrained(config=TrackerConfig(capacity=int(sys.argv[2])))
state, _ = tracker.init(frames[0])
state, out = tracker.step(state, frames[1])
t = time.perf_counter() - t0
print(json.dumps({**compile_counts(), "first_call_s": t, "import_s": t_import, "peak_rss_mb":
resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def _first_call(frames: np.ndarray, capacity: int, cache_dir: str) -> dict:
    """A fresh process: import, load the shipped weights, ``init`` and one ``step``."""
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "frames.npy")
        np.save(path, frames[:2])
        env = {**os.environ, "KLTNET_JAX_CACHE_DIR": cache_dir}
        res = subprocess.run(
            [sys.executable, "-c", _FIRST_CALL, path, str(capacity)],
            env=env,
            check=True,
            capture_output=True,
            text=True,
            timeout=900,
        )
    return json.loads(res.stdout.strip().splitlines()[-1])


ROUNDS = 3
"""Timing rounds: every variant is timed once per round, the order reversed every other round,
and the rows report the median.  A shared 2-core machine can change speed by up to 2x within
minutes (docs/log/benchmarks.md), so variants timed one after the other at different
moments are not comparable; interleaved rounds put the drift on all of them."""


def run(quick: bool = False) -> list[Row]:
    H, W, T = (240, 320, 6) if quick else (480, 640, 40)
    counts = TRACK_COUNTS[:2] if quick else TRACK_COUNTS
    rounds = 1 if quick else ROUNDS
    frames = _frames(H, W, T)
    size = f"{W}x{H}"
    which = ""
    variants = []  # (name, timing function), all compiled before the first round
    for n in counts:
        variants.append((f"klt_{n}", lambda n=n: _time_klt(frames, n)))
        tracker, which = _tracker(n, True)
        _time_online(tracker, frames[:3])
        variants.append((f"kltnet_{n}", lambda tracker=tracker: _time_online(tracker, frames)))
    n = counts[-1]
    tracker, which = _tracker(n, False)
    _time_online(tracker, frames[:3])
    _time_offline(tracker, frames[:3], n)
    variants.append(("no_redetect", lambda: _time_online(tracker, frames)))
    variants.append(("offline", lambda: _time_offline(tracker, frames, n)))
    times: dict[str, list[float]] = {name: [] for name, _ in variants}
    for r in range(rounds):
        for name, fn in variants if r % 2 == 0 else variants[::-1]:
            times[name].append(fn())
    med = {k: float(np.median(v)) for k, v in times.items()}
    spread = {
        k: (f"median of {rounds} interleaved rounds ({min(v):.1f}-{max(v):.1f} ms)" if rounds > 1 else "1 round")
        for k, v in times.items()
    }

    rows = []
    for n in counts:
        klt, ms = med[f"klt_{n}"], med[f"kltnet_{n}"]
        rows.append(
            Row(
                SECTION,
                f"opencv_klt_ms_per_frame_{n}",
                klt,
                "ms",
                notes=f"{size}, up to {n} GFTT features, 21x21, 3 levels, redetection; {spread[f'klt_{n}']}",
            )
        )
        rows.append(
            Row(
                SECTION,
                f"kltnet_ms_per_frame_{n}",
                ms,
                "ms",
                ratio_to=f"opencv_klt_ms_per_frame_{n}",
                notes=f"{size}, online, capacity {n}, redetection, {which}; {spread[f'kltnet_{n}']}",
            )
        )
        rows.append(Row(SECTION, f"kltnet_frames_per_s_{n}", 1e3 / ms, "frames/s", notes="online, with redetection"))
        rows.append(Row(SECTION, f"opencv_klt_frames_per_s_{n}", 1e3 / klt, "frames/s", notes="with redetection"))
    rows.append(
        Row(
            SECTION,
            f"kltnet_ms_per_frame_{n}_no_redetect",
            med["no_redetect"],
            "ms",
            ratio_to=f"kltnet_ms_per_frame_{n}",
            notes=f"{size}, online, the device step alone; {spread['no_redetect']}",
        )
    )
    rows.append(
        Row(
            SECTION,
            f"kltnet_offline_ms_per_frame_{n}",
            med["offline"],
            "ms",
            ratio_to=f"kltnet_ms_per_frame_{n}",
            notes=f"{size}, Tracker.track, {T} frames; {spread['offline']}",
        )
    )

    # First call in a fresh process: an empty compilation cache, then the one it filled.
    with tempfile.TemporaryDirectory() as cache:
        cold = _first_call(frames, n, cache)
        warm = _first_call(frames, n, cache)
    for name, r in (("cold", cold), ("warm", warm)):
        rows.append(
            Row(
                SECTION,
                f"first_call_s_{name}",
                r["first_call_s"],
                "s",
                ratio_to=None if name == "cold" else "first_call_s_cold",
                notes=f"fresh process to the first step's output, capacity {n}: {r['compiled']} programs "
                f"compiled, {r['cache_hits']} loaded in {r['seconds']:.1f} s; imports {r['import_s']:.1f} s",
            )
        )
    rows.append(Row(SECTION, "first_call_compiled_warm", warm["compiled"], "programs", notes="with a filled cache"))
    rows.append(Row(SECTION, "peak_rss_mb", cold["peak_rss_mb"], "MB", notes="the cold first-call process"))

    # The refiner alone for n tracks.
    model, params, r = tracker.refiner, tracker.refiner_params, tracker.patch_size
    x = jnp.asarray(np.random.default_rng(0).uniform(size=(n, r, r)).astype(np.float32))
    f = jnp.zeros((n, 2), jnp.float32)
    # The tracker's readout, then the paper's (no LK polish) on the same weights and inputs.
    paper = type(model)(dataclasses.replace(model.config, lk_iterations=0))
    for name, m in (("refiner_ms", model), ("refiner_paper_readout_ms", paper)):
        fn = jax.jit(lambda p, a, m=m: m.apply(p, a, a, a, f, f).offset)
        ms = 1e3 * time_fn(
            lambda fn=fn: jax.block_until_ready(fn(params, x)), **(QUICK_TIMING if quick else {"repeats": 7})
        )
        lk = m.config.lk_iterations
        rows.append(
            Row(
                SECTION,
                name,
                ms,
                "ms",
                ratio_to=None if name == "refiner_ms" else "refiner_ms",
                notes=f"{n} tracks, forward, "
                + (f"LK readout {lk} it. ({m.config.lk_template})" if lk else "FlowDec readout"),
            )
        )
    return rows
