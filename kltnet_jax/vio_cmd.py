"""`kltnet vio SEQUENCE --out DIR`: run a tracker over a EuRoC-layout sequence and feed its tracks
and weights to the GTSAM sliding-window VIO (``kltnet_jax.vio``); score the trajectory with evo.

``SEQUENCE`` is a folder holding ``mav0/`` (synthetic from ``python -m data_gen --format euroc``,
or a real EuRoC / TUM-VI sequence with its ``state_groundtruth_estimate0``).  The back end starts
from the ground-truth state at the first frame (visual-inertial initialisation is out of scope).

Outputs in ``DIR``: ``estimate.tum`` (keyframes, smoothed), ``estimate_frames.tum`` (every frame,
causal), ``groundtruth.tum``, ``metrics.json`` and ``metrics.md`` (ATE after SE(3) and 4-DoF
alignment, RPE, front- and back-end time per frame, the real-time factor), ``top_view.png``;
with ``--recording``, ``vio.rrd`` (rerun: frames, observations, trajectories).
"""

from __future__ import annotations

import dataclasses
import json
import queue
import sys
import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Literal

import numpy as np

from kltnet_jax.io import jsonable
from kltnet_jax.vio import VioConfig


@dataclasses.dataclass(frozen=True)
class VioArgs:
    """Visual-inertial odometry on a EuRoC-layout sequence with KLTNet or OpenCV KLT tracks."""

    sequence: Path
    """Folder holding ``mav0/`` (EuRoC ASL layout)."""
    groundtruth: Path | None = None
    """Ground-truth csv to start from and score against (8 columns: pose; 17: pose, velocity,
    biases), e.g. a re-estimated ground truth beside the original.  Default: the sequence's
    ``state_groundtruth_estimate0`` (or TUM-VI's ``mocap0``)."""
    out: Path = Path("kltnet_vio")
    """Output directory."""
    tracker: Literal["kltnet", "klt"] = "kltnet"
    """Front end: KLTNet (online, redetection on) or OpenCV KLT with VINS-Mono's loop."""
    refiner: str = "refiner"
    """KLTNet refiner: a shipped name (``kltnet_jax.pretrained.PRETRAINED_REFINERS``), a
    ``.msgpack`` export, or ``coarse`` (CoarseFlowNet alone, W = I: the paper's R1)."""
    max_features: int = 150
    """Track slots (VINS-Mono's MAX_CNT)."""
    min_distance: int = 30
    """Minimum distance between features at (re)detection, pixels."""
    sigma_px: float = 1.5
    """Pixel standard deviation of a median observation: W_px = W / sigma_px^2 (KLT: W = I)."""
    max_frames: int | None = None
    """Use only the first frames (after the first one with ground truth)."""
    imu_noise_seeds: tuple[int, ...] = ()
    """Run the back end once per IMU noise seed on the same tracks (``data_gen.resimulate_imu``:
    synthetic data_gen sequences only), each in ``DIR/imu_seed_<k>/``, their mean and spread in
    ``DIR/metrics.json``.  Empty: the IMU on disk, results in ``DIR``."""
    recording: bool = False
    """Also write ``DIR/vio.rrd`` (rerun): each frame with the observations the back end got, the
    ground-truth and estimated trajectories (4-DoF aligned; one per IMU noise seed) and the camera
    along the causal estimate of the first run."""
    vio: VioConfig = VioConfig()
    """Back-end settings."""
    pipeline: bool = False
    """Run the back end in a process of its own that takes each frame as the front end (in this
    process) makes it (``vio.VioStream``), as a live system would: the real-time factor is then
    the sequence's duration over the wall time of both together.  Off (default): the front end
    over every frame, then the back end, and the factor is the duration over the two ends' times
    added.  The estimate is the same either way (same frames, same order).  A process, not a
    thread: GTSAM's Python binding holds the GIL while it optimises, which stalls a front end in
    another thread of the same process (measured: a Python loop in a second thread ran at 6% of
    its speed during an LM solve)."""


def _frontend(args: VioArgs):
    if args.tracker == "klt":
        from kltnet_jax.eval.baselines import KltFrontEnd

        return KltFrontEnd(args.max_features, min_distance=args.min_distance)
    from kltnet_jax.tracker import Tracker, TrackerConfig

    config = TrackerConfig(capacity=args.max_features, min_distance=args.min_distance)
    if args.refiner == "coarse":
        return Tracker.coarse_only(None, config)
    if args.refiner.endswith(".msgpack"):
        return Tracker.from_files(None, args.refiner, config)
    return Tracker.pretrained(args.refiner, config)


def _first_frame_with_gt(cam_t_ns: np.ndarray, gt_t_ns: np.ndarray, tol_ns: int) -> tuple[int, int]:
    """(first frame index, its ground-truth row): the first frame within ``tol_ns`` of a GT sample."""
    idx = np.clip(np.searchsorted(gt_t_ns, cam_t_ns), 1, len(gt_t_ns) - 1)
    nearest = np.where(np.abs(gt_t_ns[idx - 1] - cam_t_ns) <= np.abs(gt_t_ns[idx] - cam_t_ns), idx - 1, idx)
    ok = np.flatnonzero(np.abs(gt_t_ns[nearest] - cam_t_ns) <= tol_ns)
    if not len(ok):
        raise ValueError(f"no camera frame lies within {tol_ns * 1e-6:.1f} ms of a ground-truth sample")
    return int(ok[0]), int(nearest[ok[0]])


def run_vio_command(args: VioArgs, frontend=None) -> dict:
    """Track, estimate, score; returns the metrics written to ``metrics.json``.  ``frontend``
    (anything with ``init(frame)`` / ``step(state, frame)`` returning ``TrackerOutput``) overrides
    the one ``args`` names (tests)."""
    from data_gen.euroc import read_euroc

    if args.max_features < 1 or not np.isfinite(args.sigma_px) or args.sigma_px <= 0:
        raise ValueError(f"--max-features must be >= 1 and --sigma-px > 0, got {args.max_features}, {args.sigma_px}")
    seq = read_euroc(args.sequence, args.groundtruth)
    if len(seq.gt_t_ns) == 0:
        raise ValueError(
            f"{args.sequence}: no ground truth (mav0/state_groundtruth_estimate0) to start from and score against"
        )
    period_ns = int(np.median(np.diff(seq.cam_t_ns))) if len(seq.cam_t_ns) > 1 else 1
    first, gt_row = _first_frame_with_gt(seq.cam_t_ns, seq.gt_t_ns, max(period_ns // 4, 1))
    frames = list(range(first, len(seq.cam_t_ns)))
    if args.max_frames is not None:
        frames = frames[: args.max_frames]
    if len(frames) < 2:
        raise ValueError(f"{args.sequence}: need at least 2 frames with ground truth, have {len(frames)}")
    t0_ns = int(seq.cam_t_ns[first])
    frontend = frontend if frontend is not None else _frontend(args)
    rec = None
    if args.recording:
        from kltnet_jax.viz import new_recording

        rec = new_recording(Path(args.out) / "vio.rrd", application_id="kltnet_vio")
    try:
        return _run(args, seq, frames, gt_row, t0_ns, frontend, rec)
    finally:
        if rec is not None:
            rec.flush()
            rec.disconnect()


def _run(args: VioArgs, seq, frames: list[int], gt_row: int, t0_ns: int, frontend, rec) -> dict:
    tracker = args.tracker if args.tracker == "klt" else f"kltnet:{args.refiner}"
    trajectories: dict = {}
    imus: list[tuple[int | None, tuple]] = []
    if not args.imu_noise_seeds:
        bg0, ba0 = (seq.gt_bias_gyro[gt_row], seq.gt_bias_accel[gt_row]) if seq.has_full_state else (np.zeros(3),) * 2
        imus.append((None, (seq.imu_t_ns, seq.gyro, seq.accel, bg0, ba0)))
    else:
        from data_gen import resimulate_imu

        for k in args.imu_noise_seeds:
            sim = resimulate_imu(args.sequence, k)
            i0 = int(np.searchsorted(sim.t_ns, seq.gt_t_ns[gt_row]))
            if i0 >= len(sim.t_ns) or sim.t_ns[i0] != seq.gt_t_ns[gt_row]:
                raise ValueError(f"{args.sequence}: the resimulated IMU has no sample at the first ground-truth time")
            imus.append((k, (sim.t_ns, sim.gyro, sim.accel, sim.bias_gyro[i0], sim.bias_accel[i0])))

    # The first back-end run takes the front end's frames as they come (args.pipeline) or after
    # it has finished; later runs (other IMU seeds) reuse the same observations.
    observations: list = []
    front_s: list[float] = []
    track = _track_frames(args, seq, frames, t0_ns, frontend, rec)
    if args.pipeline:
        result, back_s, wall_s = _pipelined(
            _backend_inputs(args, seq, frames, gt_row, t0_ns, imus[0][1]), len(frames), track, observations, front_s
        )
    else:
        for o, dt in track:
            observations.append(o)
            front_s.append(dt)
        result, back_s = _backend(args, seq, frames, gt_row, t0_ns, imus[0][1], observations)
    # Warm time: the first init and the first step (where the step is traced, compiled or loaded
    # from the cache: ~1.4 s here) are not what the front end costs per frame.
    warm = front_s[2:] if len(front_s) > 2 else front_s
    front_ms = 1e3 * float(np.mean(warm))
    pipelined_wall = wall_s - sum(front_s[: len(front_s) - len(warm)]) if args.pipeline else None

    runs = []
    for i, (k, imu) in enumerate(imus):
        if i > 0:
            result, back_s = _backend(args, seq, frames, gt_row, t0_ns, imu, observations)
        out = Path(args.out) if k is None else Path(args.out) / f"imu_seed_{k}"
        runs.append(
            _score(
                args,
                seq,
                frames,
                t0_ns,
                result,
                observations,
                front_ms,
                back_s,
                tracker,
                out,
                noise_seed=k,
                trajectories=trajectories,
                pipelined_wall_s=pipelined_wall if i == 0 else None,
                warm_frames=len(warm),
            )
        )
    _log_trajectories(rec, seq, trajectories)
    if not args.imu_noise_seeds:
        return runs[0]
    summary = _summarise(runs, args)
    out = Path(args.out)
    (out / "metrics.json").write_text(json.dumps(summary, indent=2) + "\n")
    (out / "metrics.md").write_text(_summary_table(summary))
    return summary


def _backend_worker(inputs: tuple, frames_in, messages, cache_dir: str | None) -> None:
    """The back end in its own process (``VioArgs.pipeline``): builds the stream from ``inputs``,
    says ``("ready",)``, pushes every observation from ``frames_in`` until ``None``, then sends
    ``("done", result, back_s)``; any exception goes back as ``("error", exception, traceback)``."""
    import traceback

    try:
        if cache_dir:
            from kltnet_jax._compile_cache import enable_compilation_cache

            enable_compilation_cache(cache_dir)
        from kltnet_jax import vio

        stream = vio.VioStream(*inputs)
        stream.warm_up()
        messages.put(("ready",))
        back_s = 0.0
        while (o := frames_in.get()) is not None:
            t = time.perf_counter()
            stream.push(o)
            back_s += time.perf_counter() - t
        messages.put(("done", stream.result(), back_s, stream.frames))
    except BaseException as e:  # noqa: BLE001 -- handed to the parent, which raises it
        import pickle

        try:
            pickle.dumps(e)
        except Exception:  # noqa: BLE001
            e = RuntimeError(f"{type(e).__name__}: {e}")
        messages.put(("error", e, traceback.format_exc()))


def _message(messages, process, block: bool):
    """The back-end process's next message (None if ``block`` is False and there is none); its
    error is raised here, and so is its death without a word."""
    while True:
        try:
            msg = messages.get(timeout=0.5) if block else messages.get_nowait()
        except queue.Empty:
            if not process.is_alive():
                try:  # it may have written its last message just before exiting
                    msg = messages.get(timeout=1.0)
                except queue.Empty:
                    raise RuntimeError(
                        f"the VIO back-end process exited (code {process.exitcode}) without a result"
                    ) from None
            elif not block:
                return None
            else:
                continue
        if msg[0] == "error":
            raise msg[1] from RuntimeError(f"in the VIO back-end process:\n{msg[2]}")
        return msg


def _pipelined(inputs: tuple, n_frames: int, track: Iterator, observations: list, front_s: list[float]):
    """``VioArgs.pipeline``: the back end in a spawned process (a forked JAX process is not
    safe), fed each frame as ``track`` yields it; returns ``(result, back-end seconds, wall
    seconds)``, the wall time from the first frame on (the back end's start-up, before, is not
    the pipeline's rate).  Errors of either end stop both and are raised here."""
    import multiprocessing

    import jax

    ctx = multiprocessing.get_context("spawn")
    frames_in, messages = ctx.Queue(), ctx.Queue()
    process = ctx.Process(
        target=_backend_worker,
        name="kltnet-vio-backend",
        daemon=True,
        args=(inputs, frames_in, messages, jax.config.jax_compilation_cache_dir),
    )
    process.start()
    finished = False
    try:
        _message(messages, process, block=True)  # ready
        t = time.perf_counter()
        for o, dt in track:
            observations.append(o)
            front_s.append(dt)
            frames_in.put(o)
            _message(messages, process, block=False)  # raises a back-end error as soon as it is sent
        frames_in.put(None)
        _, result, back_s, pushed = _message(messages, process, block=True)
        wall_s = time.perf_counter() - t
        finished = True
    finally:
        if not finished:  # an error on either side: the other side's work is moot
            process.terminate()
        process.join(timeout=10.0)
        if process.is_alive():
            process.kill()
            process.join()
    if pushed != n_frames:
        raise RuntimeError(f"the front end delivered {pushed} of {n_frames} frames")
    return result, back_s, wall_s


def _log_trajectories(rec, seq, trajectories: dict) -> None:
    if rec is None or not trajectories:
        return
    from kltnet_jax.viz import log_vio_trajectories

    gt = trajectories.pop("_groundtruth")
    frame_poses = trajectories.pop("_frame_poses")
    cams = np.einsum("nij,jk->nik", frame_poses, seq.T_imu_cam)
    log_vio_trajectories(rec, gt, trajectories, frame_poses=cams)


def _track_frames(args: VioArgs, seq, frames: list[int], t0_ns: int, frontend, rec=None) -> Iterator:
    """Run the front end over ``frames``, yielding per frame its observations (undistorted
    pixels, W in pixel information units) and the front end's seconds for it; each frame and its
    observations (distorted pixels, as tracked) go to ``rec`` when given."""
    from kltnet_jax import vio

    distorted = seq.calib.distortion_model != "none" and np.any(seq.calib.distortion != 0)
    state = None
    for i, j in enumerate(frames):
        frame = seq.frame(j)
        t = time.perf_counter()
        state, o = frontend.init(frame) if state is None else frontend.step(state, frame)
        dt = time.perf_counter() - t
        live = np.flatnonzero(o.valid)
        if rec is not None:
            from kltnet_jax.viz import log_vio_frame

            log_vio_frame(rec, i, frame, o.ids[live], o.positions[live], K=seq.calib.K if i == 0 else None)
        uv = o.positions[live].astype(np.float64)
        if distorted:
            uv = seq.calib.undistort(uv)
        W = vio.pixel_information(None if args.tracker == "klt" else o.weights[live], (len(live),), args.sigma_px)
        yield vio.FrameObservations((int(seq.cam_t_ns[j]) - t0_ns) * 1e-9, o.ids[live].astype(np.int64), uv, W), dt


def _backend(args: VioArgs, seq, frames: list[int], gt_row: int, t0_ns: int, imu: tuple, source: Iterable):
    """The back end over the frames of ``source`` and ``imu = (t_ns, gyro, accel, bias_gyro0,
    bias_accel0)``; returns the result and the seconds spent in the back end itself (waits for
    the front end left out)."""
    from kltnet_jax import vio

    stream = vio.VioStream(*_backend_inputs(args, seq, frames, gt_row, t0_ns, imu))
    stream.warm_up()  # not per-frame work (the front end's first, compiling frames are left out too)
    back_s = 0.0
    for o in source:
        t = time.perf_counter()
        stream.push(o)
        back_s += time.perf_counter() - t
    if stream.frames != len(frames):
        raise RuntimeError(f"the front end delivered {stream.frames} of {len(frames)} frames")
    return stream.result(), back_s


def _backend_inputs(args: VioArgs, seq, frames: list[int], gt_row: int, t0_ns: int, imu: tuple) -> tuple:
    """``vio.VioStream``'s arguments for ``imu = (t_ns, gyro, accel, bias_gyro0, bias_accel0)``."""
    from kltnet_jax import vio

    imu_t_ns, gyro, accel, bg0, ba0 = imu
    end_ns = int(seq.cam_t_ns[frames[-1]])
    imu_keep = (imu_t_ns >= t0_ns - 50_000_000) & (imu_t_ns <= end_ns + 50_000_000)
    imu_data = vio.ImuData(_seconds(imu_t_ns[imu_keep], t0_ns), gyro[imu_keep], accel[imu_keep])
    c = seq.calib
    noise = vio.ImuNoise(c.gyro_noise_density, c.accel_noise_density, c.gyro_random_walk, c.accel_random_walk)
    config = args.vio
    v0 = seq.gt_v_world[gt_row]
    if not seq.has_full_state:
        v0 = differenced_velocity(seq.gt_t_ns, seq.gt_T_world_imu[:, :3, 3], gt_row)
        config = dataclasses.replace(
            config,
            prior_velocity_sigma_mps=config.prior_unknown_velocity_sigma_mps,
            prior_gyro_bias_sigma=config.prior_unknown_gyro_bias_sigma,
            prior_accel_bias_sigma=config.prior_unknown_accel_bias_sigma,
        )
    init = vio.VioState(0.0, seq.gt_T_world_imu[gt_row], v0, bg0, ba0)
    return imu_data, vio.Calibration(c.K, seq.T_imu_cam), noise, init, config


VELOCITY_WINDOW_S = 0.1
"""Half-width of the window of ground-truth positions whose least-squares line gives the first
velocity of a pose-only ground truth (mocap positions carry ~1 mm of noise: a difference of two
200 Hz samples would be ~0.3 m/s off)."""


def differenced_velocity(
    t_ns: np.ndarray, positions: np.ndarray, row: int, half_window_s: float = VELOCITY_WINDOW_S
) -> np.ndarray:
    """World velocity ``(3,)`` at ground-truth sample ``row``: the slope of a least-squares line
    through the positions ``(M, 3)`` within ``half_window_s`` of it (at least its two neighbours)."""
    dt = (np.asarray(t_ns, np.int64) - int(t_ns[row])) * 1e-9
    near = np.abs(dt) <= half_window_s
    near[max(row - 1, 0) : row + 2] = True
    if near.sum() < 2:
        raise ValueError("differenced_velocity: need at least two ground-truth poses")
    x = dt[near] - dt[near].mean()
    y = positions[near] - positions[near].mean(0)
    return (x @ y) / (x @ x)


def _initialisation(seq) -> str:
    if seq.has_full_state:
        return "ground-truth state at the first frame (pose, velocity, biases)"
    return (
        f"ground-truth pose at the first frame; velocity from a line through the ground-truth positions within "
        f"{VELOCITY_WINDOW_S:g} s; biases zero (pose-only ground truth), with the wider priors "
        "VioConfig.prior_unknown_*"
    )


def _seconds(t_ns, t0_ns: int):
    return (np.asarray(t_ns, np.int64) - t0_ns) * 1e-9


def _score(
    args: VioArgs,
    seq,
    frames: list[int],
    t0_ns: int,
    result,
    observations: list,
    front_ms: float,
    back_s: float,
    tracker: str,
    out: Path,
    noise_seed: int | None = None,
    trajectories: dict | None = None,
    pipelined_wall_s: float | None = None,
    warm_frames: int = 0,
) -> dict:
    """Scores a back-end ``result``, writes ``out``, returns the metrics.  ``trajectories`` (for
    the recording) receives the 4-DoF aligned keyframe estimate under the run's label, and the
    ground truth and aligned causal frame poses of the first run.  ``pipelined_wall_s``: the wall
    time of front and back end running together over the last ``warm_frames`` frames (the run
    that took the frames as the front end made them)."""
    from kltnet_jax import vio

    end_ns = int(seq.cam_t_ns[frames[-1]])
    gt_keep = (seq.gt_t_ns >= t0_ns) & (seq.gt_t_ns <= end_ns)
    gt_t, gt_T = _seconds(seq.gt_t_ns[gt_keep], t0_ns), seq.gt_T_world_imu[gt_keep]
    out.mkdir(parents=True, exist_ok=True)
    # TUM files in the sensor's clock (the EuRoC stamp / 1e9), so evo lines them up with the
    # dataset's own ground truth and with other systems' outputs; taken from the integer stamps,
    # not from the back end's seconds since the first frame.
    cam_s = np.asarray(seq.cam_t_ns[frames], np.int64) * 1e-9
    vio.write_tum(out / "estimate.tum", cam_s[result.frame_index], result.T_world_imu)
    vio.write_tum(out / "estimate_frames.tum", cam_s, result.frame_T_world_imu)
    vio.write_tum(out / "groundtruth.tum", seq.gt_t_ns[gt_keep] * 1e-9, gt_T)
    for w in result.warnings:
        if noise_seed is None or noise_seed == args.imu_noise_seeds[0]:
            print(f"warning: {args.sequence}: {w}", file=sys.stderr)
    duration = float(_seconds(end_ns, t0_ns))
    back_ms = 1e3 * back_s / len(frames)
    # One end after the other; not defined for a pipelined run, whose per-frame times were
    # measured while the two ends shared the cores.
    serial = duration / (len(frames) * (front_ms + back_ms) * 1e-3) if duration > 0 and not args.pipeline else None
    pipelined = None
    if pipelined_wall_s is not None and duration > 0 and warm_frames > 0 and pipelined_wall_s > 0:
        # The warm frames' share of the sequence over the time both ends took for them.
        pipelined = duration * warm_frames / (len(frames) - 1) / pipelined_wall_s
    metrics = {
        "sequence": str(args.sequence),
        "tracker": tracker,
        "imu_noise_seed": noise_seed,
        "frames": len(frames),
        "duration_s": duration,
        "keyframes": vio.trajectory_metrics(result.t_s, result.T_world_imu, gt_t, gt_T),
        "frames_causal": vio.trajectory_metrics(result.frame_t_s, result.frame_T_world_imu, gt_t, gt_T),
        "frontend_ms_per_frame": front_ms,
        "backend_ms_per_frame": back_ms,
        "pipelined": pipelined is not None,
        "wall_ms_per_frame": None if pipelined is None else 1e3 * pipelined_wall_s / warm_frames,
        "realtime_factor": pipelined if args.pipeline else serial,
        "realtime_factor_serial": serial,
        "mean_observations_per_frame": float(np.mean([len(o.track_ids) for o in observations])),
        "warnings": list(result.warnings),
        "landmarks": result.num_landmarks,
        "low_parallax_landmarks": result.num_low_parallax_landmarks,
        "projection_factors": result.num_projection_factors,
        "outliers": result.num_outliers,
        "failures": [dataclasses.asdict(f) for f in result.failures],
        "initialisation": _initialisation(seq),
        "args": jsonable(args),
    }
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    (out / "metrics.md").write_text(_table(metrics))
    aligned = vio.ate(result.t_s, result.T_world_imu, gt_t, gt_T, alignment="4dof").alignment
    est = np.einsum("ij,njk->nik", aligned, result.T_world_imu)
    if trajectories is not None:
        trajectories["imu_on_disk" if noise_seed is None else f"imu_seed_{noise_seed}"] = est
        trajectories.setdefault("_groundtruth", gt_T)
        trajectories.setdefault("_frame_poses", np.einsum("ij,njk->nik", aligned, result.frame_T_world_imu))
    vio.plot_top_view(
        out / "top_view.png",
        (gt_t, gt_T),
        {tracker: (result.t_s, est)},
        title=f"{Path(args.sequence).name}: 4-DoF aligned",
    )
    return metrics


_SUMMARISED = (
    ("keyframes", "ate_se3_rmse_m"),
    ("keyframes", "ate_4dof_rmse_m"),
    ("frames_causal", "ate_4dof_rmse_m"),
    ("keyframes", "rpe_trans_rmse_m"),
)


def _summarise(runs: list[dict], args: VioArgs) -> dict:
    """Mean, sample standard deviation, min and max over the IMU noise seeds of each trajectory error."""
    stats = {}
    for part, key in _SUMMARISED:
        v = np.array([r[part][key] for r in runs], float)
        stats[f"{part}/{key}"] = {
            "mean": float(v.mean()),
            "std": float(v.std(ddof=1)) if len(v) > 1 else 0.0,
            "min": float(v.min()),
            "max": float(v.max()),
            "values": v.tolist(),
        }
    first = runs[0]
    return {
        "sequence": first["sequence"],
        "tracker": first["tracker"],
        "frames": first["frames"],
        "duration_s": first["duration_s"],
        "imu_noise_seeds": [r["imu_noise_seed"] for r in runs],
        "stats": stats,
        "frontend_ms_per_frame": first["frontend_ms_per_frame"],
        "backend_ms_per_frame": float(np.mean([r["backend_ms_per_frame"] for r in runs])),
        "realtime_factor": first["realtime_factor"],
        "realtime_factor_serial": first["realtime_factor_serial"],
        "pipelined": first["pipelined"],
        "failures": int(sum(len(r["failures"]) for r in runs)),
        "warnings": sorted({w for r in runs for w in r["warnings"]}),
        "args": jsonable(args),
    }


def _summary_table(m: dict) -> str:
    names = {
        "keyframes/ate_se3_rmse_m": "ATE SE(3) RMSE, keyframes (m)",
        "keyframes/ate_4dof_rmse_m": "ATE 4-DoF RMSE, keyframes (m)",
        "frames_causal/ate_4dof_rmse_m": "ATE 4-DoF RMSE, every frame, causal (m)",
        "keyframes/rpe_trans_rmse_m": "RPE translation RMSE over 1 s (m)",
    }
    head = (
        f"# VIO: {m['tracker']} on {m['sequence']} ({m['frames']} frames, {m['duration_s']:.1f} s), "
        f"IMU noise seeds {m['imu_noise_seeds']}\n\n| metric | mean | std | min | max |\n|---|---:|---:|---:|---:|\n"
    )
    head += "".join(f"\n**Warning: {w}.**\n" for w in m["warnings"])
    return head + "".join(
        f"| {names[k]} | {v['mean']:.4f} | {v['std']:.4f} | {v['min']:.4f} | {v['max']:.4f} |\n"
        for k, v in m["stats"].items()
    )


def _table(m: dict) -> str:
    k, f = m["keyframes"], m["frames_causal"]
    rows = [
        ("ATE SE(3) RMSE, keyframes (m)", f"{k['ate_se3_rmse_m']:.4f}"),
        ("ATE 4-DoF RMSE, keyframes (m)", f"{k['ate_4dof_rmse_m']:.4f}"),
        ("ATE 4-DoF RMSE, every frame, causal (m)", f"{f['ate_4dof_rmse_m']:.4f}"),
        ("RPE translation RMSE over 1 s (m)", f"{k['rpe_trans_rmse_m']:.4f}"),
        ("path length (m)", f"{k['path_length_m']:.2f}"),
        ("front end / back end (ms per frame)", f"{m['frontend_ms_per_frame']:.1f} / {m['backend_ms_per_frame']:.1f}"),
        (
            "real-time factor" + (" (front and back end together)" if m["pipelined"] else ""),
            "n/a" if m["realtime_factor"] is None else f"{m['realtime_factor']:.2f}x",
        ),
        (
            "real-time factor, one end after the other",
            "n/a" if m["realtime_factor_serial"] is None else f"{m['realtime_factor_serial']:.2f}x",
        ),
        ("observations per frame", f"{m['mean_observations_per_frame']:.0f}"),
        (
            "landmarks (of them below the parallax gate) / projection factors",
            f"{m['landmarks']} ({m['low_parallax_landmarks']}) / {m['projection_factors']}",
        ),
        ("back-end failures recovered", str(len(m["failures"]))),
    ]
    head = f"# VIO: {m['tracker']} on {m['sequence']} ({m['frames']} frames, {m['duration_s']:.1f} s)\n\n"
    head += "".join(f"**Warning: {w}.**\n\n" for w in m["warnings"])
    return head + "| metric | value |\n|---|---:|\n" + "".join(f"| {a} | {b} |\n" for a, b in rows)
