"""Shared test fixtures: float64 on demand, strict rank promotion (process-wide), a fresh PRNG key per test."""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile

# Keep the suite from oversubscribing the two cores when XLA and OpenCV both spawn threads.
os.environ.setdefault("OMP_NUM_THREADS", "2")
# One persistent compilation cache per test session, in a fresh temporary folder: many tests
# (and their subprocesses and notebook kernels, which inherit the environment) compile the same
# programs -- the shipped tracker's step above all -- and load them from here after the first.
# Never the user's cache: compile counts in tests must not depend on earlier runs.  Tests that
# count compilations count them after a first call, which a cache hit does not change;
# tests/test_compile_cache.py gives its subprocesses folders of their own.
# The first process of a session makes the folder; pytest-xdist's workers (and every other
# subprocess) inherit it through the environment, so they share one cache.
if "KLTNET_TESTS_SESSION_CACHE" not in os.environ:
    os.environ["KLTNET_TESTS_SESSION_CACHE"] = tempfile.mkdtemp(prefix="kltnet-tests-jax-cache-")
    atexit.register(shutil.rmtree, os.environ["KLTNET_TESTS_SESSION_CACHE"], ignore_errors=True)
_CACHE = os.environ["KLTNET_TESTS_SESSION_CACHE"]
if os.environ.get("KLTNET_TESTS_JAX_CACHE", "on") != "off":
    for _k, _v in {"KLTNET_JAX_CACHE_DIR": _CACHE, "JAX_COMPILATION_CACHE_DIR": _CACHE,
                   "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
                   "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0"}.items():
        os.environ[_k] = _v
else:
    os.environ["KLTNET_JAX_CACHE_DIR"] = "off"
# Compilation is most of this suite's time on a small CPU, and LLVM's optimisation of XLA:CPU's
# code is most of compilation: level 0 halves a stage-2 training step's compile time (measured
# 21 -> 12 s).  Results differ from the default level only by float rounding (operation order,
# fused multiply-adds; no fast-math at either level), which tolerances built on outside oracles
# absorb; a chaotic overfit amplifies it (tests/train/test_precision.py says how much).  What
# ships runs at XLA's default level, and the benchmarks (``kltnet bench``) measure that, never the
# tests.  KLTNET_TESTS_XLA_OPT=default runs the whole suite at the default level.
TEST_XLA_FLAGS = "" if os.environ.get("KLTNET_TESTS_XLA_OPT") == "default" else "--xla_backend_optimization_level=0"
if TEST_XLA_FLAGS and TEST_XLA_FLAGS not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {TEST_XLA_FLAGS}".strip()

import jax
import numpy as np
import pytest


@pytest.fixture
def x64():
    """Run the test body with float64 enabled (precision tests against outside oracles)."""
    with jax.enable_x64(True):
        yield


# Implicit rank promotion (``(3,) + (2, 3)`` broadcasting silently) raises, in every thread of the
# process: a global setting, not the ``jax.numpy_rank_promotion`` context manager, whose value is
# thread-local and so never reached the training loop's prefetch thread (``train/_prefetch.py``).
# Set here, when pytest imports this file: before any test module is collected, in the main process
# and in every pytest-xdist worker (each worker imports this conftest itself).
jax.config.update("jax_numpy_rank_promotion", "raise")


@pytest.fixture(autouse=True)
def _strict_rank_promotion():
    """Every test starts and ends with the process-wide guard on (a test may loosen it locally
    with the context manager, never globally)."""
    assert jax.config.jax_numpy_rank_promotion == "raise"
    yield
    assert jax.config.jax_numpy_rank_promotion == "raise", "a test changed the global rank-promotion setting"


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
