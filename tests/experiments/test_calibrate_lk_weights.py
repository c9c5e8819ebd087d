"""``experiments.calibrate_lk_weights``: which refiner it calibrates, what ``--write`` records, and
how the runner's Hessian-W rows read that record."""

from __future__ import annotations

import json
import shutil

import pytest

from experiments import calibrate_lk_weights, configs, run
from kltnet_jax.io import read_params_metadata
from kltnet_jax.pretrained import HESSIAN_GAIN_KEY, SHIPPED, load_refiner
from kltnet_jax.train import refiner as refiner_training


def test_write_records_the_gain_of_an_exported_file(tmp_path, monkeypatch, capsys):
    """An exported ``.msgpack`` is calibrated with the LK readout and Hessian W at gain 1 against
    its own median scale; ``--write`` stores the gain (4 significant digits) and how it was made
    in its sidecar, where ``load_refiner`` finds it.  (The calibration and its data source are
    tested in tests/train/test_refiner_train.py; here both are replaced to see what they are given.)"""
    data = tmp_path / "data"
    data.mkdir()
    (data / "manifest.json").write_text("{}")
    path = tmp_path / "mine.msgpack"
    for ext in (".msgpack", ".json"):
        shutil.copy(SHIPPED["refiner_fixed"].with_suffix(ext), path.with_suffix(ext))
    meta = read_params_metadata(path)
    del meta[HESSIAN_GAIN_KEY]
    path.with_suffix(".json").write_text(json.dumps(meta))
    seen = {}

    class Source:
        def __init__(self, cfg, flow_fn, flow_id):
            seen.update(train_config=cfg, flow_id=flow_id)

    def fake(model, params, source, target, n):
        assert isinstance(source, Source)
        seen.update(config=model.config, target=target, n=n)
        return 1.234567, 5.5

    monkeypatch.setattr(refiner_training, "SequenceSource", Source)
    monkeypatch.setattr(refiner_training, "calibrate_lk_weight_gain", fake)
    argv = [
        "--data",
        str(data),
        "--workdir",
        str(tmp_path / "w"),
        "--refiner",
        str(path),
        "--sequences",
        "2",
        "--write",
    ]
    assert calibrate_lk_weights.main(argv) == 0
    cfg = seen["config"]
    assert (
        cfg.lk_iterations == 5
        and cfg.lk_template == "joint"
        and cfg.lk_weights == "hessian"
        and cfg.lk_weight_gain == 1.0
    )
    assert seen["target"] == meta["median_scale"] and seen["n"] == 2
    tc = seen["train_config"]
    assert tc.data == data and tc.workdir == tmp_path / "w" and tc.tracks_per_sequence == 64
    assert seen["flow_id"] == read_params_metadata(SHIPPED["coarse_flow"])["sha256"][:16]
    rec = read_params_metadata(path)[HESSIAN_GAIN_KEY]
    assert rec["gain"] == 1.235 and rec["median_trace_at_gain_1"] == 5.5 and rec["sequences"] == 2
    assert rec["command"] == "python -m experiments.calibrate_lk_weights " + " ".join(argv)
    assert load_refiner(path, {"lk_weights": "hessian"})[0].config.lk_weight_gain == 1.235
    assert "wrote lk_hessian_gain = 1.235" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="not a weights file"):
        calibrate_lk_weights.main([*argv[:5], str(tmp_path / "missing.msgpack")])


def test_runner_hessian_rows_take_the_gain_of_their_weights(tmp_path):
    """R6-lkH / R2-lkH / *-lkW carry no gain of their own: the runner reads the one calibrated
    for the row's weights, and refuses weights without one (naming the command)."""
    rows = configs.make_rows(configs.make_experiment("smoke", tmp_path).base)
    for name in ("R6-lkH", "R2-lkH", "R6-lkW", "R2-lkW"):
        assert dict(rows[name].readout)["lk_weights"] == "hessian" and "lk_weight_gain" not in dict(rows[name].readout)
    meta = read_params_metadata(SHIPPED["refiner"])
    got = run.readout_fields(rows["R6-lkH"], meta, SHIPPED["refiner"])
    assert got == {**dict(rows["R6-lkH"].readout), "lk_weight_gain": meta[HESSIAN_GAIN_KEY]["gain"]}
    with pytest.raises(ValueError, match="x.msgpack: .*calibrate_lk_weights"):
        run.readout_fields(rows["R6-lkH"], {}, tmp_path / "x.msgpack")
    assert run.readout_fields(rows["R6-lk"], {}, tmp_path / "x.msgpack") == dict(rows["R6-lk"].readout)
