"""The commands' persistent compilation cache: a second start compiles nothing."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from kltnet_jax import _compile_cache


def _demo(out, cache) -> dict:
    env = {**os.environ, "KLTNET_JAX_CACHE_DIR": str(cache)}
    cmd = [
        sys.executable,
        "-m",
        "kltnet_jax.cli",
        "demo",
        "--out",
        str(out),
        "--frames",
        "6",
        "--width",
        "160",
        "--height",
        "128",
        "--max-features",
        "20",
        "--no-recording",
    ]
    subprocess.run(cmd, env=env, check=True, capture_output=True, timeout=600)
    return json.loads((out / "metrics.json").read_text())["compilation"]


def test_second_demo_start_compiles_nothing(tmp_path):
    cache = tmp_path / "cache"
    first = _demo(tmp_path / "a", cache)
    assert first["compiled"] > 0 and first["cache_hits"] == 0
    assert any(cache.iterdir()), "nothing was written to the cache folder"
    second = _demo(tmp_path / "b", cache)
    assert second["compiled"] == 0, second
    assert second["cache_hits"] == first["compiled"]


@pytest.mark.parametrize("value", ["off", "0", "None", "false"])
def test_environment_switches_it_off(monkeypatch, value):
    monkeypatch.setenv(_compile_cache.ENV_VAR, value)
    assert _compile_cache.enable_compilation_cache() is None


def test_default_folder_follows_xdg(monkeypatch, tmp_path):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert _compile_cache.default_cache_dir() == tmp_path / "kltnet_jax" / "jax"
