"""Seeding a runner directory with weights: the shipped ones (made by those very rows) or another
run's export, which the runner then evaluates instead of training."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from experiments import configs, seed_from_shipped
from experiments.run import SEEDED_RECORD, train_row
from kltnet_jax.io import read_params_metadata
from kltnet_jax.pretrained import SHIPPED


def _rows(out: Path):
    cfg = configs.make_experiment(
        "cpu", out, train_data=out / "no_train_data", eval_data=Path("unused"), flow_weights=SHIPPED["coarse_flow"]
    )
    return cfg, configs.make_rows(cfg.base)


def test_seeded_export_is_evaluated_not_retrained(tmp_path):
    out = tmp_path / "run"
    # Any export stands in for a campaign checkpoint: R2's file in R6's place, so the row's
    # parameters can only have come from it (training would fail: there are no training data).
    made = seed_from_shipped.seed(
        seed_from_shipped.Args(out=out, train_data=out / "no_train_data", r6=SHIPPED["refiner_fixed"])
    )
    r6_dir = next(d for d in made if d.name.startswith("tri_aniso"))
    record = json.loads((r6_dir / SEEDED_RECORD).read_text())
    assert record["sha256"] == read_params_metadata(SHIPPED["refiner_fixed"])["sha256"]
    assert not (next(d for d in made if d.name.startswith("fixed")) / SEEDED_RECORD).exists()
    cfg, rows = _rows(out)
    _, _, med, meta = train_row(rows["R6"], cfg, out, flow=None, flow_sha="unused")
    assert meta["sha256"] == record["sha256"] and med == read_params_metadata(SHIPPED["refiner_fixed"])["median_scale"]


def test_unfinished_unseeded_training_is_trained(tmp_path, monkeypatch):
    """Without the record, weights of another step count are a training to finish."""
    import types

    import kltnet_jax.train.refiner as refiner_training

    out = tmp_path / "run"
    made = seed_from_shipped.seed(
        seed_from_shipped.Args(out=out, train_data=out / "no_train_data", r6=SHIPPED["refiner_fixed"])
    )
    r6_dir = next(d for d in made if d.name.startswith("tri_aniso"))
    (r6_dir / SEEDED_RECORD).unlink()
    side = r6_dir / "refiner.json"
    side.write_text(json.dumps({**json.loads(side.read_text()), "steps": 1}))
    cfg, rows = _rows(out)
    calls = []

    def fake_train(tcfg, **kw):
        calls.append(tcfg.workdir)
        raise RuntimeError("training attempted")

    monkeypatch.setattr(refiner_training, "train_refiner", fake_train)
    with pytest.raises(RuntimeError, match="training attempted"):
        train_row(rows["R6"], cfg, out, flow=types.SimpleNamespace(pair_flow=None), flow_sha="unused")
    assert calls == [r6_dir]


def test_missing_weights_file_is_refused(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.msgpack"):
        seed_from_shipped.seed(seed_from_shipped.Args(out=tmp_path, r6=tmp_path / "nope.msgpack"))
