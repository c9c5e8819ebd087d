"""Readout copies of an export: the same parameters, the LK readout with the learned or the
Hessian W, loaded as any weights file is."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from experiments import lk_sidecars
from kltnet_jax.pretrained import SHIPPED, load_refiner, read_weights


def test_copies_load_with_their_readout_and_the_recorded_gain(tmp_path):
    src = SHIPPED["refiner_fixed"]
    gain = json.loads(src.with_suffix(".json").read_text())["lk_hessian_gain"]["gain"]
    paths = lk_sidecars.write_readout_copies(src, tmp_path, "r2")
    assert sorted(paths) == ["lk", "lkH"]
    _, ref, _ = load_refiner(src)
    for suffix, path in paths.items():
        model, params, _ = load_refiner(path)
        cfg = model.config
        assert cfg.lk_iterations == 5 and cfg.lk_template == "joint"
        assert cfg.lk_weights == ("hessian" if suffix == "lkH" else "learned")
        if suffix == "lkH":
            assert cfg.lk_weight_gain == pytest.approx(gain)
        for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(ref), strict=True):
            np.testing.assert_array_equal(a, b)
        assert read_weights(path)[1]["sha256"] == read_weights(src)[1]["sha256"]


def test_weights_without_a_calibrated_gain_are_refused(tmp_path):
    src = tmp_path / "w.msgpack"
    src.write_bytes(SHIPPED["refiner_fixed"].read_bytes())
    meta = json.loads(SHIPPED["refiner_fixed"].with_suffix(".json").read_text())
    meta.pop("lk_hessian_gain")
    src.with_suffix(".json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="calibrated Hessian-W gain"):
        lk_sidecars.write_readout_copies(src, tmp_path / "out", "x")
