"""Arrays cached on disk: computed once, read back exactly, torn files recomputed."""

from __future__ import annotations

import numpy as np

from kltnet_jax.io import cached_array


def test_cached_array_computes_once_and_recovers_from_a_torn_file(tmp_path):
    calls = []

    def compute():
        calls.append(1)
        return np.arange(12, dtype=np.float32).reshape(3, 4) / 7

    path = tmp_path / "a.npy"
    first = cached_array(path, compute)
    again = cached_array(path, compute)
    assert len(calls) == 1 and again.dtype == np.float32
    np.testing.assert_array_equal(first, again)
    assert list(tmp_path.iterdir()) == [path]  # no temporary file left behind

    path.write_bytes(path.read_bytes()[:40])  # torn mid-write
    np.testing.assert_array_equal(cached_array(path, compute), first)
    assert len(calls) == 2
