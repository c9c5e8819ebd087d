"""Shipped refiner names and readout overrides of exported weights."""

from __future__ import annotations

import json
import shutil

import pytest

from kltnet_jax.pretrained import (
    HESSIAN_GAIN_KEY,
    LK_READOUT,
    PRETRAINED_REFINERS,
    SHIPPED,
    load_refiner,
    pretrained_refiner,
)


def test_shipped_names_map_to_weights_and_readouts():
    for name, (weights, overrides) in PRETRAINED_REFINERS.items():
        path, ov = pretrained_refiner(name)
        assert path == SHIPPED[weights] and path.exists()
        assert ov == (overrides or {})
    assert pretrained_refiner("refiner")[1] == LK_READOUT and pretrained_refiner("refiner_paper")[1] == {}
    with pytest.raises(ValueError, match="unknown shipped refiner"):
        pretrained_refiner("refiner_tri_aniso")


def test_readout_overrides_change_only_the_readout():
    paper, params, _ = load_refiner(SHIPPED["refiner"])
    lk, params2, _ = load_refiner(SHIPPED["refiner"], {"lk_iterations": 3, "lk_template": "reference"})
    assert paper.config.lk_iterations == 0 and lk.config.lk_iterations == 3 and lk.config.lk_template == "reference"
    assert {f: getattr(paper.config, f) for f in ("hidden", "patches", "weights")} == {
        f: getattr(lk.config, f) for f in ("hidden", "patches", "weights")
    }
    with pytest.raises(ValueError, match="may only change"):
        load_refiner(SHIPPED["refiner"], {"hidden": 64})


def test_hessian_refiners_are_the_lk_readout_with_calibrated_hessian_weights():
    """``refiner[_fixed|_mix]_hessian``: the shipped LK readout with W from the LK information and a
    positive gain (calibrated by ``experiments.calibrate_lk_weights``); each loads."""
    for name, base in (
        ("refiner_hessian", "refiner"),
        ("refiner_fixed_hessian", "refiner_fixed"),
        ("refiner_mix_hessian", "refiner_mix"),
    ):
        path, ov = pretrained_refiner(name)
        assert path == pretrained_refiner(base)[0]
        assert {k: v for k, v in ov.items() if k in LK_READOUT} == LK_READOUT
        assert ov["lk_weights"] == "hessian" and "lk_weight_gain" not in ov
        model, _, meta = load_refiner(path, ov)
        # The gain is the one calibrated for these weights, recorded with them.
        rec = meta[HESSIAN_GAIN_KEY]
        assert rec["gain"] > 0 and "calibrate_lk_weights" in rec["command"] and base in rec["command"]
        assert model.config.lk_weights == "hessian" and model.config.lk_weight_gain == rec["gain"]
        assert model.config.lk_scale == "weights"
        # The "_w" twin: the same W, the learned scale (the tracks of ``base``).
        path_w, ov_w = pretrained_refiner(name + "_w")
        assert path_w == path and ov_w == {**ov, "lk_scale": "learned"}


def test_hessian_readout_needs_a_calibrated_gain(tmp_path):
    """Weights whose sidecar records no Hessian-W gain: the Hessian readout is refused with the
    command that measures one, unless the gain is given; ``update_params_metadata`` records one
    without touching the weights."""
    from kltnet_jax.io import read_params_metadata, update_params_metadata

    path = tmp_path / "r.msgpack"
    shutil.copy(SHIPPED["refiner"], path)
    meta = read_params_metadata(SHIPPED["refiner"])
    del meta[HESSIAN_GAIN_KEY]
    path.with_suffix(".json").write_text(json.dumps(meta))
    with pytest.raises(
        ValueError, match=r"r.msgpack: .*no calibrated Hessian-W gain.*calibrate_lk_weights --refiner .*r.msgpack"
    ):
        load_refiner(path, {"lk_weights": "hessian"})
    assert load_refiner(path, {"lk_weights": "hessian", "lk_weight_gain": 2.5})[0].config.lk_weight_gain == 2.5
    assert load_refiner(path, {"lk_weights": "learned"})[0].config.lk_weights == "learned"  # no gain needed
    update_params_metadata(path, {HESSIAN_GAIN_KEY: {"gain": 3.25}})
    model, _, new_meta = load_refiner(path, {"lk_weights": "hessian"})
    assert model.config.lk_weight_gain == 3.25
    assert {k: v for k, v in new_meta.items() if k != HESSIAN_GAIN_KEY} == meta
    assert path.read_bytes() == SHIPPED["refiner"].read_bytes()
