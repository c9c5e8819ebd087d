"""`kltnet vio SEQUENCE --out DIR`: run a tracker over a EuRoC-layout sequence and feed its tracks
and weights to the sliding-window VIO (``kltnet_jax.vio``: GTSAM's fixed-lag smoother, or with
``--backend jax`` the JAX window); score the trajectory with evo.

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
import sys
from pathlib import Path
from typing import Any, Literal

import numpy as np

from kltnet_jax import vio
from kltnet_jax.frontends import make_frontend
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
    ``.msgpack`` export, ``coarse`` (CoarseFlowNet alone, W = I: the paper's R1), or ``coarse_lk`` (the
    shipped readout on the coarse flow, no learned part)."""
    max_features: int = 150
    """Track slots (VINS-Mono's MAX_CNT)."""
    min_distance: int = 30
    """Minimum distance between features at (re)detection, pixels."""
    sigma_px: float = 1.5
    """Pixel standard deviation of a median observation: W_px = W / sigma_px^2 (KLT: W = I)."""
    match_trace: bool = False
    """Bring every front end's W to median trace 1 before ``sigma_px`` applies
    (``vio.SequenceRunConfig.match_trace``), so W = I and the learned or Hessian W compare at
    one scale."""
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
    backend: Literal["gtsam", "jax"] | None = None
    """The back end's solver: GTSAM's fixed-lag smoother or the JAX window
    (``kltnet_jax.vio.jax_backend``); sets ``--vio.backend``.  Default: ``--vio.backend``'s."""
    pipeline: bool = False
    """Run the back end in a process of its own that takes each frame as the front end makes it
    (``vio.SequenceRunConfig.pipeline``): the real-time factor is then the duration over the wall
    time of both together.  Off: one end after the other.  The estimate is the same either way."""


def run_vio_command(args: VioArgs, frontend: Any = None) -> dict[str, Any]:
    """Track, estimate, score, write ``args.out``; returns the metrics written to ``metrics.json``.
    ``frontend`` (anything with ``init(frame)`` / ``step(state, frame)`` returning
    ``TrackerOutput``) overrides the one ``args`` names (tests)."""
    from data_gen.euroc import read_euroc

    if args.max_features < 1 or not np.isfinite(args.sigma_px) or args.sigma_px <= 0:
        raise ValueError(f"--max-features must be >= 1 and --sigma-px > 0, got {args.max_features}, {args.sigma_px}")
    if args.backend is not None:  # recorded where the back end reads it
        args = dataclasses.replace(args, vio=dataclasses.replace(args.vio, backend=args.backend))
    seq = read_euroc(args.sequence, args.groundtruth)
    if len(seq.gt_t_ns) == 0:
        raise ValueError(
            f"{args.sequence}: no ground truth (mav0/state_groundtruth_estimate0) to start from and score against"
        )
    imus = None
    if args.imu_noise_seeds:
        from data_gen import resimulate_imu

        imus = [vio.ImuInput.from_simulation(resimulate_imu(args.sequence, k), k) for k in args.imu_noise_seeds]
    config = vio.SequenceRunConfig(
        vio=args.vio,
        sigma_px=args.sigma_px,
        frontend_weights=args.tracker != "klt",
        match_trace=args.match_trace,
        max_frames=args.max_frames,
        pipeline=args.pipeline,
    )
    frontend = (
        frontend
        if frontend is not None
        else make_frontend(args.tracker, args.refiner, args.max_features, args.min_distance)
    )
    label = args.tracker if args.tracker == "klt" else f"kltnet:{args.refiner}"
    rec = on_frame = None
    if args.recording:
        from kltnet_jax.viz import log_vio_frame, new_recording

        rec = new_recording(Path(args.out) / "vio.rrd", application_id="kltnet_vio")
        on_frame = lambda i, frame, ids, uv: log_vio_frame(rec, i, frame, ids, uv, K=seq.calib.K if i == 0 else None)
    try:
        try:
            run = vio.run_sequence(seq, frontend, config, imus=imus, label=label, on_frame=on_frame)
        except ValueError as e:
            raise ValueError(f"{args.sequence}: {e}") from e
        for w in run.warnings:
            print(f"warning: {args.sequence}: {w}", file=sys.stderr)
        extra = {"sequence": str(args.sequence), "args": jsonable(args)}
        metrics = vio.write_sequence_run(Path(args.out), seq, run, extra, title=Path(args.sequence).name)
        if rec is not None:
            from kltnet_jax.viz import log_vio_trajectories

            names = ["imu_on_disk" if i.seed is None else f"imu_seed_{i.seed}" for i in run.imus]
            cams = np.einsum("nij,jk->nik", run.aligned_frames, seq.T_imu_cam)
            log_vio_trajectories(rec, run.groundtruth_T_world_imu, dict(zip(names, run.aligned)), frame_poses=cams)
        return metrics
    finally:
        if rec is not None:
            rec.flush()
            rec.disconnect()
