"""`kltnet bench vio`: ``kltnet vio`` speed against real time, KLTNet and OpenCV KLT in one run.

One freshly generated ``vio``-preset sequence (EuRoC layout, 20 Hz camera; 640x480 and 200 frames,
10 s, in full; 160x128 and 24 frames with ``--quick``) goes through the command's own path
(``vio.run_sequence``: front end, GTSAM fixed-lag back end, evo) twice per front end, 150
track slots (40 in quick): once one end after the other (``pipeline=False``), for each end's
milliseconds per frame alone and ``realtime_factor_serial`` (the sequence's duration over the two
added), and once with ``SequenceRunConfig.pipeline``, the back end in a process of its own taking
each frame as it comes: ``realtime_factor`` is the duration over the wall time of both together.  Per-frame times
are warm: the first two frames, where the step is
compiled or loaded, are left out, and the back end's triangulation is compiled before the first
frame (``VioStream.warm_up``), as in the command's own metrics.  KLTNet's rows carry their
ratio to KLT's.  The back end's notes say how many observations it rejected and how many updates
it had to re-solve with QR after a Cholesky failure (one costs about 25 normal updates here;
``VioConfig.lambda_initial``): both depend on the tracks, so the back-end time is partly the
front end's doing.  The goal of the VIO issue is a real-time factor >= 1 with 150 tracks.

``klt_*_jax``: the JAX back end (``VioConfig(backend="jax")``) on KLT's tracks, one end after
the other, as a ratio to GTSAM's row of the same run (warm: a first run compiles its programs).
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

from ._report import Row

SECTION = "vio"


def run(quick: bool = False) -> list[Row]:
    import data_gen as dg
    from data_gen.euroc import read_euroc
    from data_gen.euroc_write import write_euroc_sequence
    from kltnet_jax import vio
    from kltnet_jax.frontends import make_frontend

    # The quick sizes are tests/commands/test_vio.py's, so a test session compiles the tracker once.
    width, height, frames, slots, min_dist = (160, 128, 24, 40, 12) if quick else (640, 480, 200, 150, 30)
    root = Path(tempfile.mkdtemp(prefix="kltnet-bench-vio-"))
    try:
        seq = root / "seq"
        write_euroc_sequence(seq, dg.preset("vio", sequences=1, frames=frames, width=width, height=height), 0)
        what = f"{width}x{height}, {frames} frames at 20 Hz, {slots} track slots"
        rows: list[Row] = []
        for tracker in ("klt", "kltnet"):
            runs = {
                pipe: vio.run_sequence(
                    read_euroc(seq),
                    make_frontend(tracker, max_features=slots, min_distance=min_dist),
                    vio.SequenceRunConfig(frontend_weights=tracker != "klt", pipeline=pipe),
                    label=tracker,
                ).metrics[0]
                for pipe in (False, True)
            }
            m, p = runs[False], runs[True]
            base = tracker == "klt"
            ratio = (lambda name: None) if base else (lambda name: f"klt_{name}")  # noqa: E731
            rows += [
                Row(
                    SECTION,
                    f"{tracker}_frontend_ms_per_frame",
                    m["frontend_ms_per_frame"],
                    "ms",
                    ratio_to=ratio("frontend_ms_per_frame"),
                    notes=f"{what}; front end alone",
                ),
                Row(
                    SECTION,
                    f"{tracker}_backend_ms_per_frame",
                    m["backend_ms_per_frame"],
                    "ms",
                    ratio_to=ratio("backend_ms_per_frame"),
                    notes=f"back end alone, GTSAM fixed lag, {m['mean_observations_per_frame']:.0f} "
                    "observations/frame, "
                    f"{m['outliers']} of {m['projection_factors']} factors rejected, "
                    f"{len(m['failures'])} updates re-solved by QR",
                ),
                Row(
                    SECTION,
                    f"{tracker}_realtime_factor_serial",
                    m["realtime_factor_serial"],
                    "x real time",
                    ratio_to=ratio("realtime_factor_serial"),
                    notes=f"one end after the other; ATE SE(3) {100 * m['keyframes']['ate_se3_rmse_m']:.2f} cm "
                    "(not a benchmark: one sequence, one IMU draw)",
                ),
                Row(
                    SECTION,
                    f"{tracker}_realtime_factor",
                    p["realtime_factor"],
                    "x real time",
                    ratio_to=ratio("realtime_factor"),
                    notes="back end in its own process, on each frame as it comes: "
                    f"{p['wall_ms_per_frame']:.1f} ms/frame "
                    f"wall (vs {m['frontend_ms_per_frame'] + m['backend_ms_per_frame']:.1f} one after the other)",
                ),
                Row(
                    SECTION,
                    f"{tracker}_backend_ms_per_frame_pipelined",
                    p["backend_ms_per_frame"],
                    "ms",
                    ratio_to=f"{tracker}_backend_ms_per_frame",
                    notes=f"the back end's own time while the front end ran beside it (front end "
                    f"{p['frontend_ms_per_frame']:.1f} ms/frame there)",
                ),
            ]
            if base:
                rows += _jax_rows(seq, make_frontend, slots, min_dist, m)
        return rows
    finally:
        shutil.rmtree(root, ignore_errors=True)


def _jax_rows(seq: Path, make_frontend, slots: int, min_dist: int, gtsam: dict) -> list[Row]:
    """The JAX back end on KLT's tracks, one end after the other, beside GTSAM's row of the same
    run.  Run twice: the first compiles the window's programs (or loads them from the disk
    cache), the second is timed."""
    from data_gen.euroc import read_euroc
    from kltnet_jax import vio

    config = vio.SequenceRunConfig(vio=vio.VioConfig(backend="jax"), frontend_weights=False, pipeline=False)
    m = [
        vio.run_sequence(
            read_euroc(seq), make_frontend("klt", max_features=slots, min_distance=min_dist), config, label="klt"
        ).metrics[0]
        for _ in range(2)
    ][-1]
    return [
        Row(
            SECTION,
            "klt_backend_ms_per_frame_jax",
            m["backend_ms_per_frame"],
            "ms",
            ratio_to="klt_backend_ms_per_frame",
            notes="the JAX back end (float64 window, LM + Schur complement) on the same KLT tracks, warm; "
            f"ATE SE(3) {100 * m['keyframes']['ate_se3_rmse_m']:.2f} cm vs GTSAM's "
            f"{100 * gtsam['keyframes']['ate_se3_rmse_m']:.2f} cm",
        ),
        Row(
            SECTION,
            "klt_realtime_factor_serial_jax",
            m["realtime_factor_serial"],
            "x real time",
            ratio_to="klt_realtime_factor_serial",
            notes="one end after the other, JAX back end",
        ),
    ]
