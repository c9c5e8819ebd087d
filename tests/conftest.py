"""Shared test fixtures: float64 on demand, strict rank promotion (process-wide), a fresh PRNG key per test."""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile
from pathlib import Path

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
    for _k, _v in {
        "KLTNET_JAX_CACHE_DIR": _CACHE,
        "JAX_COMPILATION_CACHE_DIR": _CACHE,
        "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
        "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0",
    }.items():
        os.environ[_k] = _v
else:
    os.environ["KLTNET_JAX_CACHE_DIR"] = "off"
# Compilation is most of this suite's time on a small CPU (measured: 38% of the in-process test
# time, tracing and lowering another 22%), and code generation is most of compilation.  Two
# XLA:CPU settings make it cheaper: LLVM's optimisation at level 0 (a stage-2 training step's
# compile 21 -> 12 s), and the older loop emitters instead of XLA:CPU's MLIR fusion emitters
# (``--xla_cpu_use_fusion_emitters=false``; the tiny flow net's training step 12.3 -> 6.2 s at
# level 0, the same loss to all printed digits; at the default level it saves nothing and its
# programs run no faster, so only the tests use it).  Results differ from the shipped settings
# only by float rounding (operation order, fused multiply-adds; no fast-math either way), which
# tolerances built on outside oracles absorb; a chaotic overfit amplifies it
# (tests/train/test_precision.py says how much).  What ships runs at XLA's defaults, and the
# benchmarks (``kltnet bench``) measure that, never the tests.  KLTNET_TESTS_XLA_OPT=default runs
# the whole suite at XLA's defaults.
TEST_XLA_FLAGS = (
    []
    if os.environ.get("KLTNET_TESTS_XLA_OPT") == "default"
    else ["--xla_backend_optimization_level=0", "--xla_cpu_use_fusion_emitters=false"]
)
for _flag in TEST_XLA_FLAGS:
    if _flag.split("=")[0] not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {_flag}".strip()

# XLA reads XLA_FLAGS when jax is first imported, so the flags are set above.
import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402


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


# Where the suite's time goes (opt-in): KLTNET_TESTS_COMPILE_PROFILE=DIR writes, per pytest
# process, DIR/<worker>.json with each test's seconds of tracing, lowering and XLA compilation
# (cache loads counted apart) besides its wall time.  Subprocesses a test starts are not seen.
_PROFILE_DIR = os.environ.get("KLTNET_TESTS_COMPILE_PROFILE")
if _PROFILE_DIR:
    import json
    import time

    _EVENTS = {
        "/jax/core/compile/jaxpr_trace_duration": "trace_s",
        "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower_s",
        "/jax/core/compile/backend_compile_duration": "compile_or_load_s",
        "/jax/compilation_cache/cache_retrieval_time_sec": "load_s",
    }
    _profile: dict[str, dict[str, float]] = {}
    _current = {"test": "(collection)"}

    def _on_duration(event: str, duration: float, **_):
        if (name := _EVENTS.get(event)) is not None:
            row = _profile.setdefault(_current["test"], {})
            row[name] = row.get(name, 0.0) + duration
            row[name[:-2] + "_n"] = row.get(name[:-2] + "_n", 0) + 1

    jax.monitoring.register_event_duration_secs_listener(_on_duration)

    @pytest.hookimpl(hookwrapper=True)
    def pytest_runtest_protocol(item, nextitem):
        _current["test"] = item.nodeid
        t0 = time.perf_counter()
        yield
        _profile.setdefault(item.nodeid, {})["wall_s"] = time.perf_counter() - t0
        _current["test"] = "(between tests)"

    def pytest_sessionfinish(session):
        out = Path(_PROFILE_DIR)
        out.mkdir(parents=True, exist_ok=True)
        worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
        (out / f"{worker}.json").write_text(json.dumps(_profile, indent=1) + "\n")
