"""Shared test fixtures: float64 on demand, strict rank promotion, a fresh PRNG key per test."""

from __future__ import annotations

import os

# Keep the suite from oversubscribing the two cores when XLA and OpenCV both spawn threads.
os.environ.setdefault("OMP_NUM_THREADS", "2")
# Commands called in-process must not read or fill the user's persistent compilation cache:
# compile counts and timings in tests would depend on earlier runs (tests/test_compile_cache.py
# turns it on in subprocesses with their own folder).
os.environ.setdefault("KLTNET_JAX_CACHE_DIR", "off")

import jax
import numpy as np
import pytest


@pytest.fixture
def x64():
    """Run the test body with float64 enabled (precision tests against outside oracles)."""
    with jax.enable_x64(True):
        yield


@pytest.fixture(autouse=True)
def _strict_rank_promotion():
    with jax.numpy_rank_promotion("raise"):
        yield


@pytest.fixture
def key(request):
    """A PRNG key derived from the test's name: different per test, identical across runs."""
    import zlib

    return jax.random.key(zlib.crc32(request.node.nodeid.encode()))


@pytest.fixture
def rng(request):
    """A NumPy generator seeded from the test's name (stable across runs: crc32, not hash())."""
    import zlib

    return np.random.default_rng(zlib.crc32(request.node.nodeid.encode()))


@pytest.fixture(scope="session")
def smoke_ablation(tmp_path_factory):
    """The ablation runner's smoke preset, run once per test session (about 3 minutes) and shared
    by the runner's tests and the notebook that reads a run directory."""
    from experiments import run

    out = tmp_path_factory.mktemp("ablation_smoke")
    assert run.main(["--preset", "smoke", "--out", str(out)]) == 0
    return out
