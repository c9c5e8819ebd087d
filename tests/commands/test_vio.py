"""`kltnet vio` end to end on a tiny generated EuRoC-layout sequence: ground-truth tracks give a
near-exact trajectory (the wiring is right), OpenCV KLT and KLTNet run through the same command,
the outputs are complete, and bad input is a one-line error."""

from __future__ import annotations

import json

import numpy as np
import pytest

import data_gen as dg
from data_gen.euroc import read_euroc
from data_gen.euroc_write import write_euroc_sequence
from kltnet_jax.cli import main
from kltnet_jax.commands.vio import VioArgs, run_vio_command

# One xdist worker for the whole module: the rendered sequence is made once, on one worker.
pytestmark = pytest.mark.xdist_group("vio_cmd_sequence")


@pytest.fixture(scope="module")
def sequence(tmp_path_factory):
    root = tmp_path_factory.mktemp("vio_seq") / "seq"
    write_euroc_sequence(root, dg.preset("vio", sequences=1, frames=40, width=160, height=128), 0)
    return root


def _oracle(seq_dir, noise_px=0.0):
    """data_gen's ground-truth front end (exact projections of scene points, VINS-style refill)."""
    scene, _ = dg.load_euroc_extras(read_euroc(seq_dir))
    return dg.GroundTruthFrontEnd(scene, capacity=60, cfg=dg.TrackConfig(min_distance=12), noise_px=noise_px)


def test_ground_truth_tracks_give_a_near_exact_trajectory(sequence, tmp_path):
    m = run_vio_command(VioArgs(sequence=sequence, out=tmp_path / "gt"), frontend=_oracle(sequence))
    # Perfect tracks and the generator's IMU noise (EuRoC densities) over 2 s: millimetres.
    assert m["keyframes"]["ate_se3_rmse_m"] < 0.005, m["keyframes"]
    assert m["keyframes"]["path_length_m"] > 0.3, "the camera must move, or a zero error proves nothing"
    noisy = run_vio_command(
        VioArgs(sequence=sequence, out=tmp_path / "noisy"), frontend=_oracle(sequence, noise_px=3.0)
    )
    assert noisy["keyframes"]["ate_se3_rmse_m"] > m["keyframes"]["ate_se3_rmse_m"], (
        "observations must reach the estimate"
    )


@pytest.mark.parametrize("tracker", ["klt", "kltnet"])
def test_command_writes_every_output(sequence, tmp_path, tracker):
    out = tmp_path / tracker
    main(
        ["vio", str(sequence), "--out", str(out), "--tracker", tracker, "--max-features", "40", "--min-distance", "12"]
    )
    m = json.loads((out / "metrics.json").read_text())
    assert m["frames"] == 40 and m["mean_observations_per_frame"] > 10
    assert m["tracker"] == ("klt" if tracker == "klt" else "kltnet:refiner")
    # A working front end on this short, textured sequence: centimetres, not metres (IMU alone
    # drifts by more than the bound once visual updates are wrong).
    assert m["keyframes"]["ate_4dof_rmse_m"] < 0.05, m["keyframes"]
    assert m["frontend_ms_per_frame"] > 0 and m["backend_ms_per_frame"] > 0 and m["realtime_factor"] > 0
    for name in ("estimate.tum", "estimate_frames.tum", "groundtruth.tum"):
        rows = np.loadtxt(out / name)
        assert rows.ndim == 2 and rows.shape[1] == 8 and np.all(np.diff(rows[:, 0]) > 0)
    assert "ATE 4-DoF" in (out / "metrics.md").read_text()
    assert (out / "top_view.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_backend_flag_runs_the_jax_back_end(sequence, tmp_path):
    """``--backend jax`` reaches the estimator, is recorded, and on the same KLT tracks lands
    where GTSAM does (a 2 s run: the window never fills, so both solve the same problem)."""
    runs = {}
    for backend in ("gtsam", "jax"):
        out = tmp_path / backend
        main(
            ["vio", str(sequence), "--out", str(out), "--tracker", "klt", "--min-distance", "12", "--backend", backend]
        )
        runs[backend] = json.loads((out / "metrics.json").read_text())
    assert runs["jax"]["args"]["vio"]["backend"] == "jax" and runs["gtsam"]["args"]["vio"]["backend"] == "gtsam"
    a, b = (runs[k]["keyframes"]["ate_se3_rmse_m"] for k in ("jax", "gtsam"))
    assert runs["jax"]["projection_factors"] > 0
    assert abs(a - b) <= max(0.05 * b, 1e-3), (a, b)


def test_pipelined_run_equals_one_end_after_the_other(sequence, tmp_path):
    """``pipeline``: the back end, in a process of its own, takes each frame while the front end makes the
    next; the estimate is the same as running the front end first (the default: same frames,
    same order), and the metrics say how the ends ran."""
    a = run_vio_command(
        VioArgs(sequence=sequence, out=tmp_path / "pipe", pipeline=True), frontend=_oracle(sequence, noise_px=0.5)
    )
    b = run_vio_command(VioArgs(sequence=sequence, out=tmp_path / "serial"), frontend=_oracle(sequence, noise_px=0.5))
    for name in ("estimate.tum", "estimate_frames.tum"):
        assert (tmp_path / "pipe" / name).read_text() == (tmp_path / "serial" / name).read_text()
    assert a["pipelined"] and not b["pipelined"]
    assert a["wall_ms_per_frame"] > 0 and b["wall_ms_per_frame"] is None
    assert b["realtime_factor"] == b["realtime_factor_serial"] > 0
    assert a["realtime_factor"] > 0 and a["realtime_factor_serial"] is None, "shared cores: no serial figure"


class _FailingFrontEnd:
    """The oracle front end, failing at its ``fail_at``-th step."""

    def __init__(self, inner, fail_at):
        self.inner, self.fail_at, self.steps = inner, fail_at, 0

    def init(self, frame):
        return self.inner.init(frame)

    def step(self, state, frame):
        self.steps += 1
        if self.steps == self.fail_at:
            raise RuntimeError("front end broke at step 5")
        return self.inner.step(state, frame)


@pytest.mark.parametrize("pipeline", [True, False])
def test_a_front_end_error_reaches_the_caller(sequence, tmp_path, pipeline):
    fe = _FailingFrontEnd(_oracle(sequence), 5)
    with pytest.raises(RuntimeError, match="front end broke at step 5"):
        run_vio_command(VioArgs(sequence=sequence, out=tmp_path / "x", pipeline=pipeline), frontend=fe)
    assert fe.steps == 5, "the front end stops at the error"


def test_bad_input_is_a_clear_error(tmp_path, sequence):
    with pytest.raises(SystemExit, match="kltnet vio"):
        main(["vio", str(tmp_path / "missing"), "--out", str(tmp_path / "o")])
    with pytest.raises(SystemExit, match="sigma-px"):
        main(["vio", str(sequence), "--out", str(tmp_path / "o"), "--sigma-px", "0"])


def test_imu_noise_seeds_rerun_the_back_end_on_the_same_tracks(tmp_path_factory, tmp_path):
    """``imu_noise_seeds``: the config's own seed reproduces the run on the IMU from disk, another
    seed changes the estimate, and the summary is the mean and spread of the runs."""
    root = tmp_path_factory.mktemp("vio_ds")
    dg.write_euroc_dataset(root, dg.preset("vio", sequences=1, frames=24, width=160, height=128), preset="vio")
    seq = root / "seq_00000"
    disk = run_vio_command(VioArgs(sequence=seq, out=tmp_path / "disk"), frontend=_oracle(seq, noise_px=0.5))
    s = run_vio_command(
        VioArgs(sequence=seq, out=tmp_path / "seeds", imu_noise_seeds=(0, 3), recording=True),
        frontend=_oracle(seq, noise_px=0.5),
    )
    from kltnet_jax.viz import logged_entities

    ents = logged_entities(tmp_path / "seeds" / "vio.rrd")  # one estimate per seed in the recording
    assert {"/vio/estimate/imu_seed_0", "/vio/estimate/imu_seed_3"} <= set(ents), sorted(ents)
    key = "keyframes/ate_se3_rmse_m"
    runs = [json.loads((tmp_path / "seeds" / f"imu_seed_{k}" / "metrics.json").read_text()) for k in (0, 3)]
    assert [r["imu_noise_seed"] for r in runs] == [0, 3]
    assert runs[0]["keyframes"]["ate_se3_rmse_m"] == disk["keyframes"]["ate_se3_rmse_m"]
    assert runs[1]["keyframes"]["ate_se3_rmse_m"] != runs[0]["keyframes"]["ate_se3_rmse_m"]
    vals = [r["keyframes"]["ate_se3_rmse_m"] for r in runs]
    assert s["stats"][key]["values"] == vals
    assert s["stats"][key]["mean"] == pytest.approx(np.mean(vals))
    assert s["stats"][key]["std"] == pytest.approx(np.std(vals, ddof=1))
    assert json.loads((tmp_path / "seeds" / "metrics.json").read_text())["imu_noise_seeds"] == [0, 3]
    assert "IMU noise seeds [0, 3]" in (tmp_path / "seeds" / "metrics.md").read_text()


def test_recording_holds_frames_observations_and_trajectories(sequence, tmp_path):
    """``--recording``: ``vio.rrd`` read back by rerun's own reader holds the frames and the
    observations on the frame timeline, the ground truth, the estimate and the camera's path."""
    from kltnet_jax.viz import logged_entities

    out = tmp_path / "rec"
    main(
        [
            "vio",
            str(sequence),
            "--out",
            str(out),
            "--tracker",
            "klt",
            "--max-features",
            "40",
            "--min-distance",
            "12",
            "--max-frames",
            "30",
            "--recording",
        ]
    )
    ents = logged_entities(out / "vio.rrd")
    for e in (
        "/vio/camera/image",
        "/vio/camera/image/rgb",
        "/vio/camera/image/observations",
        "/vio/groundtruth",
        "/vio/estimate/imu_on_disk",
        "/vio/camera",
    ):
        assert e in ents, (e, sorted(ents))
    assert any("Points2D:positions" in c for c in ents["/vio/camera/image/observations"])
    assert any("LineStrips3D:strips" in c for c in ents["/vio/estimate/imu_on_disk"])


def test_bench_vio_quick_compares_kltnet_with_klt(tmp_path, capsys):
    """``kltnet bench vio --quick``: both front ends through the command's own path, each with
    front- and back-end time and a real-time factor; KLTNet's rows are ratios to KLT's."""
    out = tmp_path / "bench.json"
    main(["bench", "vio", "--quick", "--out", str(out)])
    rows = {r["name"]: r for r in json.loads(out.read_text())["rows"] if r["section"] == "vio"}
    for tracker in ("klt", "kltnet"):
        for q in (
            "frontend_ms_per_frame",
            "backend_ms_per_frame",
            "realtime_factor",
            "realtime_factor_serial",
            "backend_ms_per_frame_pipelined",
        ):
            assert rows[f"{tracker}_{q}"]["value"] > 0, (tracker, q)
    for q in ("backend_ms_per_frame", "realtime_factor_serial"):
        r = rows[f"klt_{q}_jax"]
        assert r["value"] > 0 and r["ratio_to"] == f"klt_{q}"
    r = rows["kltnet_realtime_factor"]
    assert r["ratio_to"] == "klt_realtime_factor"
    assert r["ratio"] == pytest.approx(r["value"] / rows["klt_realtime_factor"]["value"])
    assert "kltnet_realtime_factor" in capsys.readouterr().out


def test_a_back_end_error_in_the_pipeline_process_reaches_the_caller(sequence, tmp_path):
    """``pipeline`` runs the back end in another process: an error raised there (here: the first
    frame is not at the initial state's time) comes back as itself, with the worker's traceback
    chained, and stops the front end early."""
    import dataclasses

    from kltnet_jax import vio
    from kltnet_jax.vio import _sequence

    seq = read_euroc(sequence)
    config = vio.SequenceRunConfig(pipeline=True)
    frames = list(range(len(seq.cam_t_ns)))
    t0_ns = int(seq.cam_t_ns[0])
    inputs = _sequence._backend_inputs(config, seq, frames, 0, t0_ns, _sequence.recorded_imu(seq))
    inputs = inputs[:3] + (dataclasses.replace(inputs[3], t_s=0.5),) + inputs[4:]
    track = _sequence._track_frames(config, seq, frames, t0_ns, _oracle(sequence))
    observations, front_s = [], []
    with pytest.raises(ValueError, match="init_state.t_s") as info:
        _sequence._pipelined(inputs, len(frames), track, observations, front_s)
    assert "VIO back-end process" in str(info.value.__cause__)
    assert len(observations) < len(frames), "the front end stops once the back end has failed"


def test_differenced_velocity_recovers_a_linear_motion_through_noise():
    """Pose-only ground truth: a line through 200 Hz positions with 1 mm of noise gives the
    velocity to a few mm/s (a two-sample difference would be ~0.3 m/s off)."""
    from kltnet_jax.vio import differenced_velocity

    rng = np.random.default_rng(0)
    t_ns = np.arange(400, dtype=np.int64) * 5_000_000
    v = np.array([0.3, -0.2, 0.05])
    p = (t_ns * 1e-9)[:, None] * v + rng.normal(0, 1e-3, (400, 3))
    for row in (0, 200, 399):
        np.testing.assert_allclose(differenced_velocity(t_ns, p, row), v, atol=0.02)
    np.testing.assert_allclose(differenced_velocity(t_ns, p, 200), v, atol=0.01)
