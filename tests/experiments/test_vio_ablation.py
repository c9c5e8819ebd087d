"""The VIO ablation runner: rows over sequences and IMU noise seeds, tables, resume, bad rows."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import data_gen as dg
from experiments import vio_ablation

REPO = Path(__file__).resolve().parents[2]


def test_klt_row_table_and_resume(tmp_path, monkeypatch):
    data = tmp_path / "vio"
    dg.write_euroc_dataset(data, dg.preset("vio", sequences=1, frames=24, width=160, height=128), preset="vio")
    argv = ["--out", str(tmp_path / "out"), "--data", str(data / "seq_00000"), "--seeds", "0", "4", "--only", "KLT"]
    assert vio_ablation.main(argv) == 0
    res = json.loads((tmp_path / "out" / "vio_ablation.json").read_text())
    m = res["vio"]["KLT"]
    assert m["imu_noise_seeds"] == [0, 4] and m["tracker"] == "klt"
    ate = m["stats"]["keyframes/ate_se3_rmse_m"]
    assert len(ate["values"]) == 2 and ate["values"][0] != ate["values"][1]
    md = (tmp_path / "out" / "vio_ablation.md").read_text()
    assert f"| vio | KLT | {100 * ate['mean']:.2f} ± {100 * ate['std']:.2f} |" in md

    def fail(*a, **k):
        raise AssertionError("a finished row must not run again")

    monkeypatch.setattr(vio_ablation, "_run", fail)
    assert vio_ablation.main(argv) == 0
    with pytest.raises(AssertionError):  # other seeds are another run
        vio_ablation.main([*argv[:5], "1", "--only", "KLT"])
    with pytest.raises(AssertionError):  # so are other back-end settings
        vio_ablation.main([*argv, "--lambda-initial", "1e-5"])
    # A record written before a VioConfig field existed is the same run while the field keeps
    # the value such records ran at: its default, or the value its UNRECORDED metadata names
    # where the default changed later (lambda_initial: GTSAM's 1e-5, before the default became 0.1).
    path = tmp_path / "out" / "vio" / "KLT" / "metrics.json"
    rec = json.loads(path.read_text())
    assert rec["args"]["vio"]["lambda_initial"] == 0.1
    del rec["args"]["vio"]["robust_kernel"]  # a field kept at its default
    path.write_text(json.dumps(rec))
    assert vio_ablation.main(argv) == 0
    del rec["args"]["vio"]["lambda_initial"]
    path.write_text(json.dumps(rec))
    with pytest.raises(AssertionError):  # stands for 1e-5: another run than the default 0.1
        vio_ablation.main(argv)
    path.write_text(json.dumps(rec))
    assert vio_ablation.main([*argv, "--lambda-initial", "1e-5"]) == 0


def test_sequences_of_one_dataset_are_rows_of_their_own(tmp_path):
    """Two sequences of one dataset get a label each (and a result folder each), and a result
    folder that holds another sequence's run is an error, never taken as this one's."""
    data = tmp_path / "vio"
    dg.write_euroc_dataset(data, dg.preset("vio", sequences=2, frames=24, width=160, height=128), preset="vio")
    seqs = [str(data / "seq_00000"), str(data / "seq_00001")]
    assert vio_ablation.main(["--out", str(tmp_path / "out"), "--data", *seqs, "--seeds", "0", "--only", "KLT"]) == 0
    res = json.loads((tmp_path / "out" / "vio_ablation.json").read_text())
    assert sorted(res) == ["vio_00000", "vio_00001"]
    assert [res[k]["KLT"]["sequence"] for k in sorted(res)] == seqs
    ate = [res[k]["KLT"]["stats"]["keyframes/ate_se3_rmse_m"]["mean"] for k in sorted(res)]
    assert ate[0] != ate[1]
    md = (tmp_path / "out" / "vio_ablation.md").read_text()
    assert f"| KLT | {100 * np.mean(ate):.2f} | {100 * np.median(ate):.2f} | {100 * max(ate):.2f} | 2 of 2 |" in md, md
    # Alone, a sequence is labelled by its dataset: seq_00001 would land in seq_00000's folder.
    assert vio_ablation.main(["--out", str(tmp_path / "one"), "--data", seqs[0], "--seeds", "0", "--only", "KLT"]) == 0
    with pytest.raises(ValueError, match="holds the results of .*seq_00000, not of .*seq_00001"):
        vio_ablation.main(["--out", str(tmp_path / "one"), "--data", seqs[1], "--seeds", "0", "--only", "KLT"])
    assert vio_ablation.sequence_labels([Path("a/seq_00003"), Path("b/seq_00003"), Path("euroc/MH_01")]) == [
        "a",
        "b",
        "MH_01",
    ]
    with pytest.raises(ValueError, match="same label"):
        vio_ablation.sequence_labels([Path("a/seq_00003"), Path("a/seq_00003")])


def test_unknown_row_is_an_error(tmp_path):
    with pytest.raises(SystemExit, match="unknown rows"):
        vio_ablation.main(["--out", str(tmp_path), "--data", str(tmp_path), "--only", "R42"])


def test_runner_rows_need_a_finished_runner_training(tmp_path):
    """R3 / R4 / R5 / P-two come from a runner directory: without one, or before its training
    finished, the error names the row and what to run."""
    argv = ["--out", str(tmp_path / "out"), "--data", str(tmp_path), "--only", "R4"]
    with pytest.raises(SystemExit, match=r"\['R4'\] need --runner-out or --runner-weights"):
        vio_ablation.main(argv)
    with pytest.raises(SystemExit, match="one of the two"):
        vio_ablation.main([*argv, "--runner-out", str(tmp_path / "runner"), "--runner-weights", str(tmp_path)])
    with pytest.raises(SystemExit, match="R3: no finished training at .*experiments.run --only R3"):
        vio_ablation.main([*argv, "--runner-out", str(tmp_path / "runner")])


def test_runner_rows_resolve_to_the_runner_trainings(tmp_path):
    """Each runner row maps to the refiner its own training directory holds (the runner's path
    rule, ``experiments.run.training_dir``), and only a finished one is taken."""
    import shutil

    from experiments import configs
    from experiments.run import training_dir
    from kltnet_jax.pretrained import SHIPPED

    runner, train_data = tmp_path / "runner", tmp_path / "train"
    cfg = configs.make_experiment(
        "cpu", runner, train_data=train_data, eval_data=tmp_path, flow_weights=SHIPPED["coarse_flow"]
    )
    rows = configs.make_rows(cfg.base)
    dirs = {}
    for name in vio_ablation.RUNNER_ROWS:
        dirs[name] = training_dir(runner, rows[name], cfg.train_data)
        dirs[name].mkdir(parents=True)
        for ext in (".msgpack", ".json"):  # any finished 400-step export
            shutil.copy(SHIPPED["refiner_fixed"].with_suffix(ext), dirs[name] / ("refiner" + ext))
    assert len(set(dirs.values())) == 4
    got = vio_ablation.runner_rows(runner, train_data)
    assert got == {n: {"refiner": str(dirs[n] / "refiner.msgpack")} for n in vio_ablation.RUNNER_ROWS}
    side = dirs["P-two"] / "refiner.json"
    side.write_text(json.dumps({**json.loads(side.read_text()), "steps": 399}))
    with pytest.raises(FileNotFoundError, match="P-two: no finished training"):
        vio_ablation.runner_rows(runner, train_data)


def test_runner_rows_from_exported_weights(tmp_path):
    """``--runner-weights DIR`` takes ``DIR/<row>.msgpack`` with its sidecar for every runner row
    (the committed weights of the table resolve); a missing file or sidecar is named with its row."""
    import shutil

    from kltnet_jax.pretrained import SHIPPED

    committed = REPO / "experiments/results/runner_rows_2026-12-17/weights"
    got = vio_ablation.runner_weight_files(committed)
    assert got == {n: {"refiner": str(committed / f"{n}.msgpack")} for n in vio_ablation.RUNNER_ROWS}
    for n in vio_ablation.RUNNER_ROWS:
        for ext in (".msgpack", ".json"):
            shutil.copy(SHIPPED["refiner_fixed"].with_suffix(ext), tmp_path / (n + ext))
    assert set(vio_ablation.runner_weight_files(tmp_path)) == set(vio_ablation.RUNNER_ROWS)
    (tmp_path / "R5.json").unlink()
    with pytest.raises(FileNotFoundError, match=r"R5: no exported refiner .*R5.json is missing"):
        vio_ablation.runner_weight_files(tmp_path)
    (tmp_path / "R4.msgpack").unlink()
    argv = ["--out", str(tmp_path / "out"), "--data", str(tmp_path), "--only", "R4", "--runner-weights", str(tmp_path)]
    with pytest.raises(SystemExit, match=r"R4: no exported refiner .*R4.msgpack is missing"):
        vio_ablation.main(argv)


def test_summary_counts_the_lowest_row_per_sequence():
    def rec(x):
        return {"stats": {"keyframes/ate_se3_rmse_m": {"mean": x}}}

    results = {
        "a": {"KLT": rec(0.02), "R6": rec(0.01)},
        "b": {"KLT": rec(0.03), "R6": rec(0.05)},
        "c": {"KLT": rec(0.04), "R6": rec(0.02)},
    }
    summ = vio_ablation.summary(results, ["KLT", "R6"])
    assert summ["KLT"] == {"mean": pytest.approx(0.03), "median": 0.03, "max": 0.04, "lowest_on": 1, "sequences": 3}
    assert summ["R6"] == {"mean": pytest.approx(0.08 / 3), "median": 0.02, "max": 0.05, "lowest_on": 2, "sequences": 3}
    assert "| R6 | 2.67 | 2.00 | 5.00 | 2 of 3 |" in vio_ablation.summary_table(summ)


SEMIREAL_SOURCE = REPO.parent / "shared" / "realdata" / "euroc_V1_02_medium_imu_gt_40s"


@pytest.mark.skipif(not SEMIREAL_SOURCE.is_dir(), reason="the project's shared/realdata is not here")
def test_a_recorded_imu_runs_once_and_resumes(tmp_path, monkeypatch):
    """A semi-real sequence (real IMU) is one run with its own IMU, whatever --seeds says, and
    reads back as a finished row."""
    from data_gen.semireal import write_semireal_dataset

    data = tmp_path / "v102"
    write_semireal_dataset(data, dg.preset("vio", sequences=1, frames=30, width=160, height=128), SEMIREAL_SOURCE)
    assert vio_ablation.real_imu(data / "seq_00000")
    argv = ["--out", str(tmp_path / "out"), "--data", str(data / "seq_00000"), "--seeds", "0", "1", "--only", "KLT"]
    assert vio_ablation.main(argv) == 0
    m = json.loads((tmp_path / "out" / "vio_ablation.json").read_text())["v102"]["KLT"]
    assert m["imu_noise_seeds"] == [] and len(m["stats"]["keyframes/ate_se3_rmse_m"]["values"]) == 1
    monkeypatch.setattr(vio_ablation, "_run", lambda *a, **k: (_ for _ in ()).throw(AssertionError("rerun")))
    assert vio_ablation.main(argv) == 0
