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
