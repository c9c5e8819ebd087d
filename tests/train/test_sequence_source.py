"""Stage-2 batches read back from the on-disk grayscale clip cache equal the ones decoded from PNG."""

from __future__ import annotations

import numpy as np

import data_gen as dg
from kltnet_jax.ops import to_gray
from kltnet_jax.train.refiner import RefinerTrainConfig, SequenceSource


def _zero_flow(a, b):
    return np.zeros((a.shape[0] // 4, a.shape[1] // 4, 2), np.float32)


def test_gray_cache_round_trip_and_torn_file(tmp_path):
    data = tmp_path / "data"
    dg.write_dataset(data, dg.preset("debug", sequences=2, frames=8), "debug")
    cfg = RefinerTrainConfig(
        data=data,
        workdir=tmp_path / "run",
        seq_len=6,
        tracks_per_sequence=8,
        sequences_per_step=2,
        min_parallax_deg=0.3,
    )
    first = SequenceSource(cfg, _zero_flow, "zero")
    ref = first.batch(3)
    cached = sorted((cfg.workdir / "gray_cache").glob("*.npy"))
    assert len(cached) == len({first.ds.names[i] for i in first.indices})
    ds = dg.Dataset(data)
    rgb, K, T = ds.frames(first.indices[0])
    np.testing.assert_array_equal(
        np.load(cfg.workdir / "gray_cache" / f"{ds.names[first.indices[0]]}_6.npy"), to_gray(rgb[:6])
    )
    np.testing.assert_array_equal(ds.calibration(first.indices[0])[0], K)
    np.testing.assert_array_equal(ds.calibration(first.indices[0])[1], T)

    # A fresh source (empty memory cache) reads the files; a torn file is recomputed, not trusted.
    cached[0].write_bytes(cached[0].read_bytes()[:100])
    again = SequenceSource(cfg, _zero_flow, "zero").batch(3)
    assert ref.keys() == again.keys()
    for k in ref:
        np.testing.assert_array_equal(ref[k], again[k])
    np.testing.assert_array_equal(np.load(cached[0]).shape, (6, 120, 160))
