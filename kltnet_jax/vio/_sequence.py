"""A front end and the back end over a recorded sequence: :func:`run_sequence` tracks every frame,
feeds the back end (after the front end, or in a process of its own as frames come), and scores
the estimate against the sequence's ground truth; :func:`write_sequence_run` writes the TUM
trajectories, ``metrics.json`` / ``metrics.md`` and the top view.

The sequence is anything with the fields of ``data_gen.EurocSequence`` (``cam_t_ns``, ``frame(j)``,
``calib``, ``T_imu_cam``, ``imu_t_ns`` / ``gyro`` / ``accel``, ``gt_t_ns`` / ``gt_T_world_imu`` /
``gt_v_world`` / ``gt_bias_*`` and ``has_full_state``); the front end is anything with
``init(frame)`` / ``step(state, frame)`` returning an output with ``ids``, ``positions``, ``valid``
and ``weights`` (the online tracker, OpenCV KLT's front end, data_gen's ground-truth one).
"""

from __future__ import annotations

import dataclasses
import json
import queue
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any, cast

import numpy as np

from ._backend import VioResult, VioStream
from ._config import VioConfig
from ._metrics import ate, trajectory_metrics, write_tum
from ._observations import DEFAULT_SIGMA_PX, pixel_information
from ._plot import plot_top_view
from ._types import Calibration, FrameObservations, ImuData, ImuNoise, VioState


@dataclasses.dataclass(frozen=True)
class ImuInput:
    """IMU samples for one back-end run: ``t_ns (M,)`` int64 in the camera's clock, ``gyro`` and
    ``accel (M, 3)``, and, where a simulation knows them, the true biases at every sample
    ``(M, 3)``: the start state takes them at the first ground-truth time, which must then be a
    sample.  Without them the start biases are the ground truth's (zero for a pose-only one).
    ``seed`` labels a resimulated draw (``data_gen.resimulate_imu``); None is the IMU recorded
    with the sequence."""

    t_ns: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    bias_gyro: np.ndarray | None = None
    bias_accel: np.ndarray | None = None
    seed: int | None = None

    @classmethod
    def from_simulation(cls, sim: Any, seed: int) -> ImuInput:
        """A resimulated draw (``data_gen.resimulate_imu(sequence, seed)``: ``t_ns``, ``gyro``,
        ``accel``, ``bias_gyro``, ``bias_accel``)."""
        return cls(sim.t_ns, sim.gyro, sim.accel, sim.bias_gyro, sim.bias_accel, seed=seed)


@dataclasses.dataclass(frozen=True)
class SequenceRunConfig:
    """How :func:`run_sequence` runs a front end and the back end over a sequence."""

    vio: VioConfig = VioConfig()
    """Back-end settings."""
    sigma_px: float = DEFAULT_SIGMA_PX
    """Pixel standard deviation of a median observation: W_px = W / sigma_px^2."""
    frontend_weights: bool = True
    """Pass the front end's W to the back end; False uses W = I (OpenCV KLT has no weights)."""
    match_trace: bool = False
    """Divide every W by the median trace of all the front end's W so far (this frame's
    included; causal), so that W = I, the learned W and the Hessian W all enter the back end at
    median trace 1 and only their shapes and relative sizes differ.  Off: W as the front end
    gives it (W = I has trace 2, the learned W median trace ~1)."""
    max_frames: int | None = None
    """Use only the first frames (after the first one with ground truth)."""
    pipeline: bool = False
    """Run the back end in a process of its own that takes each frame as the front end (in this
    process) makes it, as a live system would: the real-time factor is then the duration over
    the wall time of both together.  Off: the front end over every frame, then the back end, and
    the factor is the duration over the two ends' times added.  The estimate is the same either
    way.  A process, not a thread: GTSAM's Python binding holds the GIL while it optimises, which
    stalls a front end in another thread of the same process (measured: a Python loop in a second
    thread ran at 6% of its speed during an LM solve)."""


@dataclasses.dataclass(frozen=True)
class SequenceRun:
    """What :func:`run_sequence` measured: one back-end run per IMU input, on the same tracks.

    ``metrics[i]`` (plain Python values) holds ``keyframes`` and ``frames_causal`` (ATE after SE(3)
    and 4-DoF alignment, RPE, path length; ``vio.trajectory_metrics``), the front- and back-end
    milliseconds per frame, the real-time factors, the landmark and factor counts, failures and
    warnings.  ``aligned[i]`` is the 4-DoF aligned keyframe estimate ``(K, 4, 4)``;
    ``aligned_frames`` the first run's aligned causal per-frame poses."""

    label: str
    frames: tuple[int, ...]
    t0_ns: int
    observations: tuple[FrameObservations, ...]
    imus: tuple[ImuInput, ...]
    results: tuple[VioResult, ...]
    metrics: tuple[dict[str, Any], ...]
    aligned: tuple[np.ndarray, ...]
    aligned_frames: np.ndarray
    groundtruth_t_ns: np.ndarray
    groundtruth_T_world_imu: np.ndarray

    @property
    def warnings(self) -> tuple[str, ...]:
        """The first run's degradation warnings (no visual factors, too few per keyframe, ...)."""
        return tuple(self.results[0].warnings)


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


def initialisation_note(sequence: Any) -> str:
    """How :func:`run_sequence` starts the back end on ``sequence`` (recorded in the metrics)."""
    if sequence.has_full_state:
        return "ground-truth state at the first frame (pose, velocity, biases)"
    return (
        f"ground-truth pose at the first frame; velocity from a line through the ground-truth positions within "
        f"{VELOCITY_WINDOW_S:g} s; biases zero (pose-only ground truth), with the wider priors "
        "VioConfig.prior_unknown_*"
    )


def recorded_imu(sequence: Any) -> ImuInput:
    """The sequence's own IMU; the start biases come from its ground truth."""
    return ImuInput(sequence.imu_t_ns, sequence.gyro, sequence.accel)


def first_frame_with_groundtruth(cam_t_ns: np.ndarray, gt_t_ns: np.ndarray, tol_ns: int) -> tuple[int, int]:
    """(first frame index, its ground-truth row): the first frame within ``tol_ns`` of a GT sample."""
    idx = np.clip(np.searchsorted(gt_t_ns, cam_t_ns), 1, len(gt_t_ns) - 1)
    nearest = np.where(np.abs(gt_t_ns[idx - 1] - cam_t_ns) <= np.abs(gt_t_ns[idx] - cam_t_ns), idx - 1, idx)
    ok = np.flatnonzero(np.abs(gt_t_ns[nearest] - cam_t_ns) <= tol_ns)
    if not len(ok):
        raise ValueError(f"no camera frame lies within {tol_ns * 1e-6:.1f} ms of a ground-truth sample")
    return int(ok[0]), int(nearest[ok[0]])


FrameCallback = Callable[[int, np.ndarray, np.ndarray, np.ndarray], None]
"""``on_frame(i, frame, ids, positions)``: each frame as tracked (distorted pixels), e.g. to log it."""


def run_sequence(
    sequence: Any,
    frontend: Any,
    config: SequenceRunConfig = SequenceRunConfig(),
    *,
    imus: Sequence[ImuInput] | None = None,
    label: str = "",
    on_frame: FrameCallback | None = None,
) -> SequenceRun:
    """Track ``sequence`` with ``frontend``, estimate with the back end once per IMU input (the
    recorded IMU when ``imus`` is None) on the same tracks, score each run against the ground
    truth.  The back end starts from the ground-truth state at the first frame that has one."""
    if not np.isfinite(config.sigma_px) or config.sigma_px <= 0:
        raise ValueError(f"sigma_px must be finite and > 0, got {config.sigma_px}")
    if len(sequence.gt_t_ns) == 0:
        raise ValueError("the sequence has no ground truth to start from and score against")
    period_ns = int(np.median(np.diff(sequence.cam_t_ns))) if len(sequence.cam_t_ns) > 1 else 1
    first, gt_row = first_frame_with_groundtruth(sequence.cam_t_ns, sequence.gt_t_ns, max(period_ns // 4, 1))
    frames = list(range(first, len(sequence.cam_t_ns)))
    if config.max_frames is not None:
        frames = frames[: config.max_frames]
    if len(frames) < 2:
        raise ValueError(f"need at least 2 frames with ground truth, have {len(frames)}")
    t0_ns = int(sequence.cam_t_ns[first])
    imus = tuple(imus) if imus is not None else (recorded_imu(sequence),)
    if not imus:
        raise ValueError("imus is empty")
    inputs = [_backend_inputs(config, sequence, frames, gt_row, t0_ns, imu) for imu in imus]

    # The first back-end run takes the front end's frames as they come (config.pipeline) or
    # after it has finished; later runs (other IMU draws) reuse the same observations.
    observations: list[FrameObservations] = []
    front_s: list[float] = []
    track = _track_frames(config, sequence, frames, t0_ns, frontend, on_frame)
    wall_s = None
    if config.pipeline:
        result, back_s, wall_s = _pipelined(inputs[0], len(frames), track, observations, front_s)
    else:
        for o, dt in track:
            observations.append(o)
            front_s.append(dt)
        result, back_s = _backend(inputs[0], len(frames), observations)
    # Warm time: the first init and the first step (where the step is traced, compiled or loaded
    # from the cache) are not what the front end costs per frame.
    warm = front_s[2:] if len(front_s) > 2 else front_s
    front_ms = 1e3 * float(np.mean(warm))
    pipelined_wall = wall_s - sum(front_s[: len(front_s) - len(warm)]) if wall_s is not None else None

    end_ns = int(sequence.cam_t_ns[frames[-1]])
    gt_keep = (sequence.gt_t_ns >= t0_ns) & (sequence.gt_t_ns <= end_ns)
    gt_t_ns, gt_T = np.asarray(sequence.gt_t_ns[gt_keep], np.int64), sequence.gt_T_world_imu[gt_keep]
    results, metrics, aligned = [], [], []
    aligned_frames = np.zeros((0, 4, 4))
    for i, imu in enumerate(imus):
        if i > 0:
            result, back_s = _backend(inputs[i], len(frames), observations)
        m, T_align = _score(
            config,
            sequence,
            frames,
            t0_ns,
            result,
            observations,
            front_ms,
            back_s,
            (gt_t_ns, gt_T),
            pipelined_wall_s=pipelined_wall if i == 0 else None,
            warm_frames=len(warm),
        )
        m = {"tracker": label, "imu_noise_seed": imu.seed, **m}
        results.append(result)
        metrics.append(m)
        aligned.append(np.einsum("ij,njk->nik", T_align, result.T_world_imu))
        if i == 0:
            aligned_frames = np.einsum("ij,njk->nik", T_align, result.frame_T_world_imu)
    return SequenceRun(
        label=label,
        frames=tuple(frames),
        t0_ns=t0_ns,
        observations=tuple(observations),
        imus=imus,
        results=tuple(results),
        metrics=tuple(metrics),
        aligned=tuple(aligned),
        aligned_frames=aligned_frames,
        groundtruth_t_ns=gt_t_ns,
        groundtruth_T_world_imu=gt_T,
    )


def _seconds(t_ns, t0_ns: int):
    return (np.asarray(t_ns, np.int64) - t0_ns) * 1e-9


def _track_frames(
    config: SequenceRunConfig,
    sequence: Any,
    frames: list[int],
    t0_ns: int,
    frontend: Any,
    on_frame: FrameCallback | None = None,
) -> Iterator[tuple[FrameObservations, float]]:
    """Run the front end over ``frames``, yielding per frame its observations (undistorted
    pixels, W in pixel information units) and the front end's seconds for it."""
    calib = sequence.calib
    distorted = calib.distortion_model != "none" and np.any(calib.distortion != 0)
    traces = MedianTrace()
    state = None
    for i, j in enumerate(frames):
        frame = sequence.frame(j)
        t = time.perf_counter()
        state, o = frontend.init(frame) if state is None else frontend.step(state, frame)
        dt = time.perf_counter() - t
        live = np.flatnonzero(o.valid)
        if on_frame is not None:
            on_frame(i, frame, o.ids[live], o.positions[live])
        uv = o.positions[live].astype(np.float64)
        if distorted:
            uv = calib.undistort(uv)
        W_front = np.asarray(o.weights[live], np.float64) if config.frontend_weights else None
        if config.match_trace:
            W_front = traces.normalise(np.broadcast_to(np.eye(2), (len(live), 2, 2)) if W_front is None else W_front)
        W = pixel_information(W_front, (len(live),), config.sigma_px)
        t_s = (int(sequence.cam_t_ns[j]) - t0_ns) * 1e-9
        yield FrameObservations(t_s, o.ids[live].astype(np.int64), uv, W), dt


class MedianTrace:
    """The running median of the traces of every W seen so far (``SequenceRunConfig.match_trace``)."""

    def __init__(self) -> None:
        self._traces: list[np.ndarray] = []

    def normalise(self, W: np.ndarray) -> np.ndarray:
        """``W (P, 2, 2)`` divided by the median trace over all W so far, these included."""
        W = np.asarray(W, np.float64)
        if len(W):
            self._traces.append(np.trace(W, axis1=-2, axis2=-1))
        if not self._traces:
            return W
        m = float(np.median(np.concatenate(self._traces)))
        if not np.isfinite(m) or m <= 0:
            raise ValueError(f"the front end's W have a median trace of {m}: cannot match their scale")
        return W / m


def replay_backend(
    sequence: Any, run: SequenceRun, config: SequenceRunConfig = SequenceRunConfig(), *, frames: int | None = None
) -> VioStream:
    """A fresh back end fed ``run``'s observations again (its first IMU input), up to ``frames``
    frames (all by default): the estimator as it stood there, e.g. to take its window with
    :meth:`VioStream.window` under ``config.vio.backend == "jax"``."""
    period_ns = int(np.median(np.diff(sequence.cam_t_ns))) if len(sequence.cam_t_ns) > 1 else 1
    _, gt_row = first_frame_with_groundtruth(sequence.cam_t_ns, sequence.gt_t_ns, max(period_ns // 4, 1))
    stream = VioStream(*_backend_inputs(config, sequence, list(run.frames), gt_row, run.t0_ns, run.imus[0]))
    for o in run.observations[: len(run.observations) if frames is None else frames]:
        stream.push(o)
    return stream


def _backend_inputs(
    config: SequenceRunConfig, sequence: Any, frames: list[int], gt_row: int, t0_ns: int, imu: ImuInput
) -> tuple[ImuData, Calibration, ImuNoise, VioState, VioConfig]:
    """:class:`VioStream`'s arguments: the IMU around the frames' span, the start state at ground
    truth row ``gt_row`` (velocity differenced and wide bias priors for a pose-only ground truth)."""
    simulated = imu.bias_gyro is not None and imu.bias_accel is not None
    i0 = int(np.searchsorted(imu.t_ns, sequence.gt_t_ns[gt_row]))
    if simulated and (i0 >= len(imu.t_ns) or imu.t_ns[i0] != sequence.gt_t_ns[gt_row]):
        raise ValueError("the resimulated IMU has no sample at the first ground-truth time")
    end_ns = int(sequence.cam_t_ns[frames[-1]])
    keep = (imu.t_ns >= t0_ns - 50_000_000) & (imu.t_ns <= end_ns + 50_000_000)
    imu_data = ImuData(_seconds(imu.t_ns[keep], t0_ns), imu.gyro[keep], imu.accel[keep])
    c = sequence.calib
    noise = ImuNoise(c.gyro_noise_density, c.accel_noise_density, c.gyro_random_walk, c.accel_random_walk)
    vio_config = config.vio
    if imu.bias_gyro is not None and imu.bias_accel is not None:
        bg0, ba0 = imu.bias_gyro[i0], imu.bias_accel[i0]
    elif sequence.has_full_state:
        bg0, ba0 = sequence.gt_bias_gyro[gt_row], sequence.gt_bias_accel[gt_row]
    else:
        bg0, ba0 = np.zeros(3), np.zeros(3)
    if sequence.has_full_state:
        v0 = sequence.gt_v_world[gt_row]
    else:
        v0 = differenced_velocity(sequence.gt_t_ns, sequence.gt_T_world_imu[:, :3, 3], gt_row)
        vio_config = dataclasses.replace(
            vio_config,
            prior_velocity_sigma_mps=vio_config.prior_unknown_velocity_sigma_mps,
            prior_gyro_bias_sigma=vio_config.prior_unknown_gyro_bias_sigma,
            prior_accel_bias_sigma=vio_config.prior_unknown_accel_bias_sigma,
        )
    init = VioState(0.0, sequence.gt_T_world_imu[gt_row], v0, bg0, ba0)
    return imu_data, Calibration(c.K, sequence.T_imu_cam), noise, init, vio_config


def _backend(inputs: tuple, n_frames: int, source: Iterable[FrameObservations]) -> tuple[VioResult, float]:
    """The back end over the frames of ``source``; returns the result and the seconds spent in the
    back end itself (waits for the front end left out)."""
    stream = VioStream(*inputs)
    stream.warm_up()  # not per-frame work (the front end's first, compiling frames are left out too)
    back_s = 0.0
    for o in source:
        t = time.perf_counter()
        stream.push(o)
        back_s += time.perf_counter() - t
    if stream.frames != n_frames:
        raise RuntimeError(f"the front end delivered {stream.frames} of {n_frames} frames")
    return stream.result(), back_s


def _backend_worker(inputs: tuple, frames_in, messages, cache_dir: str | None) -> None:
    """The back end in its own process (``SequenceRunConfig.pipeline``): builds the stream from
    ``inputs``, says ``("ready",)``, pushes every observation from ``frames_in`` until ``None``,
    then sends ``("done", result, back_s, frames)``; any exception goes back as ``("error",
    exception, traceback)``."""
    import traceback

    try:
        if cache_dir:
            from kltnet_jax._compile_cache import enable_compilation_cache

            enable_compilation_cache(cache_dir)
        stream = VioStream(*inputs)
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


def _pipelined(
    inputs: tuple,
    n_frames: int,
    track: Iterator[tuple[FrameObservations, float]],
    observations: list,
    front_s: list[float],
) -> tuple[VioResult, float, float]:
    """The back end in a spawned process (a forked JAX process is not safe), fed each frame as
    ``track`` yields it; returns ``(result, back-end seconds, wall seconds)``, the wall time from
    the first frame on (the back end's start-up, before, is not the pipeline's rate).  Errors of
    either end stop both and are raised here."""
    import multiprocessing

    import jax

    ctx = multiprocessing.get_context("spawn")
    frames_in, messages = ctx.Queue(), ctx.Queue()
    process = ctx.Process(
        target=_backend_worker,
        name="kltnet-vio-backend",
        daemon=True,
        args=(inputs, frames_in, messages, cast(Any, jax.config).jax_compilation_cache_dir),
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


def _score(
    config: SequenceRunConfig,
    sequence: Any,
    frames: list[int],
    t0_ns: int,
    result: VioResult,
    observations: list[FrameObservations],
    front_ms: float,
    back_s: float,
    groundtruth: tuple[np.ndarray, np.ndarray],
    pipelined_wall_s: float | None = None,
    warm_frames: int = 0,
) -> tuple[dict[str, Any], np.ndarray]:
    """The metrics of one back-end ``result`` and its 4-DoF alignment to the ground truth.
    ``pipelined_wall_s``: the wall time of front and back end running together over the last
    ``warm_frames`` frames (the run that took the frames as the front end made them)."""
    gt_t, gt_T = _seconds(groundtruth[0], t0_ns), groundtruth[1]
    end_ns = int(sequence.cam_t_ns[frames[-1]])
    duration = float(_seconds(end_ns, t0_ns))
    back_ms = 1e3 * back_s / len(frames)
    # One end after the other; not defined for a pipelined run, whose per-frame times were
    # measured while the two ends shared the cores.
    serial = duration / (len(frames) * (front_ms + back_ms) * 1e-3) if duration > 0 and not config.pipeline else None
    pipelined = None
    if pipelined_wall_s is not None and duration > 0 and warm_frames > 0 and pipelined_wall_s > 0:
        # The warm frames' share of the sequence over the time both ends took for them.
        pipelined = duration * warm_frames / (len(frames) - 1) / pipelined_wall_s
    metrics = {
        "frames": len(frames),
        "duration_s": duration,
        "keyframes": trajectory_metrics(result.t_s, result.T_world_imu, gt_t, gt_T),
        "frames_causal": trajectory_metrics(result.frame_t_s, result.frame_T_world_imu, gt_t, gt_T),
        "frontend_ms_per_frame": front_ms,
        "backend_ms_per_frame": back_ms,
        "pipelined": pipelined is not None,
        "wall_ms_per_frame": None
        if pipelined is None or pipelined_wall_s is None
        else 1e3 * pipelined_wall_s / warm_frames,
        "realtime_factor": pipelined if config.pipeline else serial,
        "realtime_factor_serial": serial,
        "mean_observations_per_frame": float(np.mean([len(o.track_ids) for o in observations])),
        "warnings": list(result.warnings),
        "landmarks": result.num_landmarks,
        "low_parallax_landmarks": result.num_low_parallax_landmarks,
        "projection_factors": result.num_projection_factors,
        "outliers": result.num_outliers,
        "failures": [dataclasses.asdict(f) for f in result.failures],
        "initialisation": initialisation_note(sequence),
    }
    T_align = ate(result.t_s, result.T_world_imu, gt_t, gt_T, alignment="4dof").alignment
    return metrics, T_align


SUMMARISED = (
    ("keyframes", "ate_se3_rmse_m"),
    ("keyframes", "ate_4dof_rmse_m"),
    ("frames_causal", "ate_4dof_rmse_m"),
    ("keyframes", "rpe_trans_rmse_m"),
)
"""The trajectory errors summarised over IMU draws, as ``(part, key)`` of a run's metrics."""


def summarise_runs(runs: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Mean, sample standard deviation, min and max over runs (IMU draws) of each error in
    :data:`SUMMARISED`, with the first run's identification and times."""
    stats = {}
    for part, key in SUMMARISED:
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
        **{k: first[k] for k in ("sequence", "tracker") if k in first},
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
    }


def write_sequence_run(
    out: Path, sequence: Any, run: SequenceRun, extra: dict[str, Any] | None = None, title: str = ""
) -> dict[str, Any]:
    """Write ``run`` under ``out`` and return its metrics (each run's with ``extra`` merged in).

    One run on the recorded IMU goes to ``out`` itself; runs on resimulated IMU draws each go to
    ``out/imu_seed_<k>/``, with their :func:`summarise_runs` summary in ``out/metrics.json``.
    Each run folder holds ``estimate.tum`` (keyframes, smoothed), ``estimate_frames.tum`` (every
    frame, causal), ``groundtruth.tum`` -- all in the sensor's clock (the EuRoC stamp / 1e9), so
    evo lines them up with the dataset's own ground truth and other systems' outputs --,
    ``metrics.json``, ``metrics.md`` and ``top_view.png``."""
    out = Path(out)
    extra = dict(extra or {})
    single = len(run.imus) == 1 and run.imus[0].seed is None
    cam_s = np.asarray(sequence.cam_t_ns, np.int64)[list(run.frames)] * 1e-9
    gt_t_s = run.groundtruth_t_ns * 1e-9
    gt_rel = (run.groundtruth_t_ns - run.t0_ns) * 1e-9
    written = []
    for imu, result, m, est in zip(run.imus, run.results, run.metrics, run.aligned):
        folder = out if single else out / f"imu_seed_{imu.seed}"
        folder.mkdir(parents=True, exist_ok=True)
        write_tum(folder / "estimate.tum", cam_s[result.frame_index], result.T_world_imu)
        write_tum(folder / "estimate_frames.tum", cam_s, result.frame_T_world_imu)
        write_tum(folder / "groundtruth.tum", gt_t_s, run.groundtruth_T_world_imu)
        m = {**extra, **m}
        (folder / "metrics.json").write_text(json.dumps(m, indent=2) + "\n")
        (folder / "metrics.md").write_text(metrics_table(m))
        plot_top_view(
            folder / "top_view.png",
            (gt_rel, run.groundtruth_T_world_imu),
            {run.label: (result.t_s, est)},
            title=f"{title}: 4-DoF aligned" if title else "4-DoF aligned",
        )
        written.append(m)
    if single:
        return written[0]
    summary = {**extra, **summarise_runs(written)}
    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.json").write_text(json.dumps(summary, indent=2) + "\n")
    (out / "metrics.md").write_text(summary_table(summary))
    return summary


def summary_table(m: dict[str, Any]) -> str:
    """:func:`summarise_runs`'s result as markdown."""
    names = {
        "keyframes/ate_se3_rmse_m": "ATE SE(3) RMSE, keyframes (m)",
        "keyframes/ate_4dof_rmse_m": "ATE 4-DoF RMSE, keyframes (m)",
        "frames_causal/ate_4dof_rmse_m": "ATE 4-DoF RMSE, every frame, causal (m)",
        "keyframes/rpe_trans_rmse_m": "RPE translation RMSE over 1 s (m)",
    }
    head = (
        f"# VIO: {m.get('tracker', '')} on {m.get('sequence', '')} ({m['frames']} frames, {m['duration_s']:.1f} s), "
        f"IMU noise seeds {m['imu_noise_seeds']}\n\n| metric | mean | std | min | max |\n|---|---:|---:|---:|---:|\n"
    )
    head += "".join(f"\n**Warning: {w}.**\n" for w in m["warnings"])
    return head + "".join(
        f"| {names[k]} | {v['mean']:.4f} | {v['std']:.4f} | {v['min']:.4f} | {v['max']:.4f} |\n"
        for k, v in m["stats"].items()
    )


def metrics_table(m: dict[str, Any]) -> str:
    """One run's metrics as markdown."""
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
    head = (
        f"# VIO: {m.get('tracker', '')} on {m.get('sequence', '')} ({m['frames']} frames, {m['duration_s']:.1f} s)\n\n"
    )
    head += "".join(f"**Warning: {w}.**\n\n" for w in m["warnings"])
    return head + "| metric | value |\n|---|---:|\n" + "".join(f"| {a} | {b} |\n" for a, b in rows)
