"""Configs rebuilt from a manifest, and one rendered sequence's IMU under other noise seeds."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

import data_gen as dg
from data_gen.storage import config_dict, sequence_seed


@pytest.mark.parametrize("name", sorted(dg.PRESETS))
def test_config_from_dict_inverts_the_manifest_form(name):
    cfg = dg.preset(name)
    back = dg.config_from_dict(dg.DatasetConfig, json.loads(json.dumps(config_dict(cfg))))
    assert back == cfg


def test_config_from_dict_rejects_unknown_fields():
    with pytest.raises(ValueError, match="no field"):
        dg.config_from_dict(dg.ImuConfig, {"rate_hz": 200.0, "rate": 1})


def test_resimulated_imu_matches_disk_and_a_full_render(tmp_path):
    cfg = dg.preset("vio", sequences=1, frames=5, width=64, height=48)
    dg.write_euroc_dataset(tmp_path, cfg, preset="vio")
    seq_dir = tmp_path / "seq_00000"
    disk = dg.read_euroc(seq_dir)

    same = dg.resimulate_imu(seq_dir, cfg.sequence.imu.noise_seed)
    np.testing.assert_array_equal(same.t_ns, disk.imu_t_ns)
    np.testing.assert_array_equal(same.gyro, disk.gyro)
    np.testing.assert_array_equal(same.accel, disk.accel)
    np.testing.assert_array_equal(same.bias_gyro, disk.gt_bias_gyro)

    other = dg.resimulate_imu(seq_dir, 7)
    rendered = dg.generate_vi_sequence(cfg.sequence, sequence_seed(cfg, 0), noise_seed=7).imu
    for f in dataclasses.fields(other):
        np.testing.assert_array_equal(getattr(other, f.name), getattr(rendered, f.name))
    # Another draw of the noise on the same motion: different samples, same scale of difference.
    d = other.gyro - disk.gyro
    assert np.abs(d).max() > 0
    assert np.abs(d).max() < 0.2  # rad/s: a few sigma of white noise + bias, not another motion


def test_resimulate_needs_a_generated_dataset(tmp_path):
    with pytest.raises(dg.DatasetError, match="manifest"):
        dg.resimulate_imu(tmp_path / "nothing", 1)
