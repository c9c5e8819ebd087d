"""`kltnet bench training`: stage-1 and stage-2 training throughput and memory.

Both stages run their real loss (``train.flow`` / ``train.refiner``) through the same jitted,
data-parallel step ``fit`` uses, on a freshly generated data_gen dataset at the configs' default
sizes (stage 1: 4 pairs, 256x320 crops of 640x480 frames; stage 2: 2 sequences x 32 tracks x 24
frames at 640x480).  Rows:

- device step time (batch already on the devices) and the resulting pairs/s or tracks/s, float32
  and bfloat16 compute (``compute_dtype``), the bf16 rows as ratios to float32;
- peak memory: XLA's buffer assignment of the compiled step (arguments + outputs + temporaries,
  per device; what the step needs, whatever the backend), and the allocator's peak where the
  backend reports one (GPUs; CPUs do not);
- the stage-2 float32 step with the LK readout in the loop (``lk_in_loop``), and on the earlier
  code paths, each as a ratio to the current float32 step, timed in the same rounds;
- stage 2 through ``fit`` itself (host batch building from the dataset included) with and without
  the background prefetch thread, the prefetch row as a ratio to the one without.
"""

from __future__ import annotations

import atexit
import dataclasses
import functools
import shutil
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ._report import QUICK_TIMING, Row

SECTION = "training"


@functools.cache
def _dataset(quick: bool) -> Path:
    """The sections' stage-2 dataset, rendered once per process (``training`` and ``profile``
    both read it) into a folder removed at exit."""
    import data_gen as dg

    root = Path(tempfile.mkdtemp(prefix="kltnet-bench-data-"))
    atexit.register(shutil.rmtree, root, ignore_errors=True)
    cfg = dg.preset(
        "train", sequences=2, frames=8 if quick else 24, width=320 if quick else 640, height=240 if quick else 480
    )
    dg.write_dataset(root, cfg, "train")
    return root


def _peak_bytes(compiled) -> int | None:
    try:
        m = compiled.memory_analysis()
    except Exception:  # not every backend implements it
        return None
    if m is None:
        return None
    return int(m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes - m.alias_size_in_bytes)


def _allocator_peak() -> int | None:
    stats = jax.devices()[0].memory_stats()
    return None if not stats else stats.get("peak_bytes_in_use")


def _prepare_step(loss_fn, params, optim, batch_np) -> tuple[Callable[[], float], int | None]:
    """One jitted training step (fit's own cached step) compiled and warmed up on a batch already on
    the devices: ``(run, peak)``, where ``run()`` takes one step and returns its seconds."""
    from kltnet_jax.train import TrainState, compiled_train_step, data_mesh, make_optimizer, replicate, shard_batch

    mesh = data_mesh()
    step, _ = compiled_train_step(loss_fn, optim, True, mesh)  # fit's own cached step (see the fit rows)
    params = jax.tree.map(jnp.array, params)  # a copy: the step donates its state
    box = [
        replicate(
            TrainState(jnp.asarray(0, jnp.int32), params, make_optimizer(optim).init(params), jax.random.key(0)), mesh
        )
    ]
    batch = shard_batch(batch_np, mesh)
    peak = _peak_bytes(step.lower(box[0], batch).compile())

    def run() -> float:
        t0 = time.perf_counter()
        box[0], m = step(box[0], batch)
        jax.block_until_ready(m)
        return time.perf_counter() - t0

    run()  # compile + warm-up
    return run, peak


def _rounds(runs: dict[str, Callable[[], float]], repeats: int) -> dict[str, list[float]]:
    """Seconds of every step of each program, timed in rounds (one step of each per round), so a
    slow spell of the shared machine falls on all of them alike and their ratios stay fair."""
    times: dict[str, list[float]] = {k: [] for k in runs}
    for _ in range(repeats):
        for k, run in runs.items():
            times[k].append(run())
    return times


def _medians(times: dict[str, list[float]]) -> dict[str, float]:
    return {k: float(np.median(v)) for k, v in times.items()}


def _time_interleaved(runs: dict[str, Callable[[], float]], repeats: int) -> dict[str, float]:
    """Median seconds per step of each program over :func:`_rounds`."""
    return _medians(_rounds(runs, repeats))


def _time_step(loss_fn, params, optim, batch_np, repeats: int) -> tuple[float, int | None]:
    """Median seconds of one jitted training step on a batch already on the devices."""
    run, peak = _prepare_step(loss_fn, params, optim, batch_np)
    return _time_interleaved({"step": run}, repeats)["step"], peak


def _mb(b: int | None) -> float:
    return float("nan") if b is None else b / 2**20


STAGE2_ROUNDS = 15
"""Rounds of the stage-2 timing (every program once per round).  Seven rounds gave the current
step's ratio to the original program as 4.55x, 4.61x, 5.40x and 6.37x in four runs on one idle
2-core machine, where 21 rounds of the two programs alone gave 5.92-6.06x three times: a shared
machine's slow spells need more rounds than that to average out."""


def run(quick: bool = False) -> list[Row]:
    from kltnet_jax.models import CoarseFlowConfig, init_coarse_flow, init_refiner
    from kltnet_jax.pretrained import SHIPPED, FlowPredictor, read_weights
    from kltnet_jax.train import LoopConfig, OptimConfig, fit
    from kltnet_jax.train.flow import FlowTrainConfig, PairSource
    from kltnet_jax.train.flow import make_loss_fn as flow_loss
    from kltnet_jax.train.refiner import RefinerTrainConfig, SequenceSource
    from kltnet_jax.train.refiner import make_loss_fn as refiner_loss

    rows: list[Row] = []
    repeats = QUICK_TIMING["repeats"] if quick else 5
    # quick (tests, smoke runs) skips bfloat16: tests/train/test_precision.py covers that path.
    dtypes = ("float32",) if quick else ("float32", "bfloat16")
    dev = f"{jax.device_count()} x {jax.devices()[0].platform}"
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        data = _dataset(quick)

        # Stage 1.
        fcfg = FlowTrainConfig(data=data)
        if quick:
            fcfg = dataclasses.replace(
                fcfg,
                batch_size=2,
                augment=dataclasses.replace(fcfg.augment, crop_size=(128, 160)),
                model=CoarseFlowConfig(iterations=2, dw_kernel=3),
            )
        batch = PairSource(fcfg).batch(0)
        B = fcfg.batch_size
        crop = fcfg.augment.crop_size
        ms = {}
        for dtype in dtypes:
            cfg = dataclasses.replace(fcfg, compute_dtype=dtype)
            model, params = init_coarse_flow(jax.random.key(0), cfg.model, crop)
            t, peak = _time_step(flow_loss(model, cfg), params, cfg.optim, batch, repeats)
            name = f"stage1_step_ms_{dtype}"
            ms[dtype] = name
            rows.append(
                Row(
                    SECTION,
                    name,
                    1e3 * t,
                    "ms",
                    ratio_to=None if dtype == "float32" else ms["float32"],
                    notes=f"{B} pairs, {crop[1]}x{crop[0]} crops, {dev}",
                )
            )
            rows.append(Row(SECTION, f"stage1_pairs_per_s_{dtype}", B / t, "pairs/s"))
            rows.append(
                Row(
                    SECTION,
                    f"stage1_step_memory_MB_{dtype}",
                    _mb(peak),
                    "MB",
                    notes="XLA buffer assignment of the compiled step, per device",
                )
            )

        # Stage 2 (the shipped CoarseFlowNet makes the coarse flows, as in training).
        rcfg = RefinerTrainConfig(data=data, workdir=tmp / "refiner", median_sequences=1)
        if quick:
            rcfg = dataclasses.replace(rcfg, seq_len=8, tracks_per_sequence=16, min_parallax_deg=0.3)
        flow_path = SHIPPED["coarse_flow"] if SHIPPED["coarse_flow"].exists() else None
        if flow_path is not None:
            flow_fn, flow_id = FlowPredictor.load(flow_path).pair_flow, read_weights(flow_path)[1]["sha256"][:16]
        else:
            fm, fp = init_coarse_flow(jax.random.key(0), CoarseFlowConfig(), (64, 64))
            flow_fn, flow_id = FlowPredictor(fm, fp).pair_flow, "random"
        src = SequenceSource(rcfg, flow_fn, flow_id)
        batch = src.batch(0)
        n_tracks = rcfg.sequences_per_step * rcfg.tracks_per_sequence
        what = f"{rcfg.sequences_per_step} seqs x {rcfg.tracks_per_sequence} tracks x {rcfg.seq_len} frames"
        ms = {}
        steps = 3 if quick else 8
        optim = OptimConfig(total_steps=steps, warmup_steps=0)
        losses, runs, peaks, notes = {}, {}, {}, {}
        for dtype in dtypes:
            cfg = dataclasses.replace(rcfg, compute_dtype=dtype)
            model, params = init_refiner(jax.random.key(0), cfg.model_config)
            losses[dtype] = refiner_loss(model, cfg)
            runs[dtype], peaks[dtype] = _prepare_step(losses[dtype], params, optim, batch)
            notes[dtype] = f"{what}, {dev}"
        # The same float32 step on the earlier code paths: the strided convolutions differentiated
        # by JAX's own transpose rules (RefinerConfig.conv_grad="xla", which also stores what the
        # current program recomputes), and that plus the vmap of per-sequence scans
        # (unroll="per_sequence"): the program before any rewrite.  Quick runs (tests, smoke) skip
        # them: two more compilations of the slowest programs.
        earlier = () if quick else (("xla_conv_grad", "xla", "batched"), ("original", "xla", "per_sequence"))
        variants = {
            tag: (
                dataclasses.replace(
                    rcfg, unroll=unroll, refiner=dataclasses.replace(rcfg.refiner, conv_grad=conv_grad)
                ),
                f"{what}, conv_grad={conv_grad}, unroll={unroll}",
            )
            for tag, conv_grad, unroll in earlier
        }
        # The shipped readout in the loop (experiments/campaigns/lk_loop, R6): the half-resolution
        # LK level, the joint 5-iteration LK after FlowDec, the corrected Hessian W, ConfDec_lk.
        if not quick:
            variants["lk_in_loop"] = (
                dataclasses.replace(
                    rcfg,
                    coarse_lk=True,
                    refiner=dataclasses.replace(
                        rcfg.refiner,
                        lk_iterations=5,
                        lk_template="joint",
                        lk_weights="corrected_hessian",
                        lk_weight_gain=0.6037,
                        conf_lk=True,
                    ),
                ),
                f"{what}, the LK readout in the loop (unrolled, corrected Hessian W, conf_lk, coarse_lk)",
            )
        for tag, (cfg, note) in variants.items():
            model, params = init_refiner(jax.random.key(0), cfg.model_config)
            runs[tag], _ = _prepare_step(refiner_loss(model, cfg), params, optim, batch)
            notes[tag] = note
        # Every program compiled first, then timed in rounds: the machine's drift (+-25% within
        # minutes on a shared machine) would otherwise land on one program and not the other.
        times = _rounds(runs, repeats if quick else STAGE2_ROUNDS)
        sec = _medians(times)
        for dtype in dtypes:
            t = sec[dtype]
            name = f"stage2_step_ms_{dtype}"
            ms[dtype] = name
            rows.append(
                Row(
                    SECTION,
                    name,
                    1e3 * t,
                    "ms",
                    ratio_to=None if dtype == "float32" else ms["float32"],
                    notes=notes[dtype] + ("" if quick else ", timed in rounds with the rows below"),
                )
            )
            rows.append(
                Row(
                    SECTION,
                    f"stage2_tracks_per_s_{dtype}",
                    n_tracks / t,
                    "tracks/s",
                    notes=f"{n_tracks * (rcfg.seq_len - 1) / t:.0f} observations/s",
                )
            )
            rows.append(
                Row(
                    SECTION,
                    f"stage2_step_memory_MB_{dtype}",
                    _mb(peaks[dtype]),
                    "MB",
                    notes="XLA buffer assignment of the compiled step, per device",
                )
            )
        for tag in variants:
            t = sec[tag]
            per_round = np.asarray(times[tag]) / np.asarray(times["float32"])
            lo, hi = np.percentile(per_round, [10, 90])
            rows.append(
                Row(
                    SECTION,
                    f"stage2_step_ms_float32_{tag}",
                    1e3 * t,
                    "ms",
                    ratio_to=ms["float32"],
                    notes=f"{notes[tag]}; ratio per round {lo:.2f}-{hi:.2f} (10th-90th percentile of {len(per_round)})",
                )
            )
            rows.append(
                Row(
                    SECTION,
                    f"stage2_tracks_per_s_float32_{tag}",
                    n_tracks / t,
                    "tracks/s",
                    notes=f"{n_tracks * (rcfg.seq_len - 1) / t:.0f} observations/s",
                )
            )

        # Stage 2 through fit: host batch building (frames, tracks, cached flows) included.
        # The float32 step above compiled fit's own cached step: the timed runs measure steps only.
        model, params = init_refiner(jax.random.key(0), rcfg.model_config)
        loss = losses["float32"]
        base = None
        for depth in (0, 2):
            loop = LoopConfig(prefetch=depth, progress=False, checkpoint_every=10**6, log_every=10**6)
            t0 = time.perf_counter()
            res = fit(loss, params, src.batch, tmp / f"fit{depth}", optim=optim, loop=loop)
            dt = (time.perf_counter() - t0) / res.steps_run
            assert res.num_compiles == 0
            name = f"stage2_fit_ms_per_step_prefetch{depth}"
            rows.append(
                Row(
                    SECTION,
                    name,
                    1e3 * dt,
                    "ms",
                    ratio_to=base,
                    notes=f"fit() incl. batch building from disk and one checkpoint, {steps} steps",
                )
            )
            base = base or name
        peak = _allocator_peak()
        if peak is not None:
            rows.append(Row(SECTION, "allocator_peak_MB", _mb(peak), "MB", notes="device allocator, whole section"))
    return rows
