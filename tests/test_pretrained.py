"""Shipped refiner names and readout overrides of exported weights."""

from __future__ import annotations

import pytest

from kltnet_jax.pretrained import LK_READOUT, PRETRAINED_REFINERS, SHIPPED, load_refiner, pretrained_refiner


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
        f: getattr(lk.config, f) for f in ("hidden", "patches", "weights")}
    with pytest.raises(ValueError, match="may only change"):
        load_refiner(SHIPPED["refiner"], {"hidden": 64})


def test_hessian_refiners_are_the_lk_readout_with_calibrated_hessian_weights():
    """``refiner[_fixed|_mix]_hessian``: the shipped LK readout with W from the LK information and a
    positive gain (calibrated by ``experiments.calibrate_lk_weights``); each loads."""
    for name, base in (("refiner_hessian", "refiner"), ("refiner_fixed_hessian", "refiner_fixed"),
                       ("refiner_mix_hessian", "refiner_mix")):
        path, ov = pretrained_refiner(name)
        assert path == pretrained_refiner(base)[0]
        assert {k: v for k, v in ov.items() if k in LK_READOUT} == LK_READOUT
        assert ov["lk_weights"] == "hessian" and ov["lk_weight_gain"] > 0
        model, _, _ = load_refiner(path, ov)
        assert model.config.lk_weights == "hessian" and model.config.lk_weight_gain == ov["lk_weight_gain"]
        assert model.config.lk_scale == "weights"
        # The "_w" twin: the same W, the learned scale (the tracks of ``base``).
        path_w, ov_w = pretrained_refiner(name + "_w")
        assert path_w == path and ov_w == {**ov, "lk_scale": "learned"}
