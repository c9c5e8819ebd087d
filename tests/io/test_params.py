"""Exported weights below the training stack: round trip, sidecar, clear errors, no optax/orbax."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pytest

from kltnet_jax.io import jsonable, load_exported_params, read_params_metadata, save_params
from kltnet_jax.pretrained import read_weights


def _params():
    return {
        "dense": {"kernel": jnp.arange(6.0).reshape(2, 3), "bias": jnp.array([1.5, -2.0])},
        "scale": jnp.asarray(3, jnp.int32),
    }


def test_save_and_load_roundtrip_with_sidecar(tmp_path):
    p = _params()
    side = save_params(tmp_path / "w.msgpack", p, {"seed": 3, "config": {"shape": (2, 3)}, "err": float("inf")})
    back = load_exported_params(tmp_path / "w.msgpack")
    np.testing.assert_array_equal(back["dense"]["kernel"], p["dense"]["kernel"])
    np.testing.assert_array_equal(back["dense"]["bias"], p["dense"]["bias"])
    typed = load_exported_params(tmp_path / "w.msgpack", target=p)
    assert typed["scale"].dtype == jnp.int32 and int(typed["scale"]) == 3
    meta = read_params_metadata(tmp_path / "w.msgpack")
    assert side == tmp_path / "w.json" and meta["seed"] == 3 and meta["config"]["shape"] == [2, 3]
    assert meta["param_count"] == 9 and meta["err"] == float("inf")
    assert meta["sha256"] == hashlib.sha256((tmp_path / "w.msgpack").read_bytes()).hexdigest()
    assert not list(tmp_path.glob("*.tmp")), "temporary files left behind"
    assert read_weights(tmp_path / "w.msgpack")[1]["sha256"] == meta["sha256"]


def test_clear_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="not found"):
        read_weights(tmp_path / "missing.msgpack")
    with pytest.raises(IsADirectoryError, match="exported weights"):
        read_weights(tmp_path)
    (tmp_path / "lonely.msgpack").write_bytes(b"")
    with pytest.raises(FileNotFoundError, match="sidecar"):
        read_params_metadata(tmp_path / "lonely.msgpack")


def test_jsonable_keeps_meaning():
    import dataclasses
    from pathlib import Path

    @dataclasses.dataclass(frozen=True)
    class Inner:
        size: tuple[int, int] = (3, 4)

    @dataclasses.dataclass(frozen=True)
    class Outer:
        inner: Inner = Inner()
        path: Path = Path("/a/b")
        value: float = float("nan")

    out = jsonable({"cfg": Outer(), "arr": np.array([1.0, np.inf]), "n": np.int64(7), 2: np.float32(0.5)})
    assert out["cfg"]["inner"]["size"] == [3, 4] and out["cfg"]["path"] == "/a/b"
    assert np.isnan(out["cfg"]["value"]) and out["arr"] == [1.0, float("inf")]
    assert out["n"] == 7 and type(out["n"]) is int and out["2"] == 0.5
    strict = jsonable({"arr": np.array([1.0, np.inf]), "x": float("nan")}, strict=True)
    assert strict == {"arr": [1.0, None], "x": None}
    json.dumps(strict, allow_nan=False)  # standard JSON


def test_loading_the_shipped_tracker_does_not_import_training():
    code = (
        "import sys, kltnet_jax; kltnet_jax.Tracker.pretrained(); "
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('optax', 'orbax', 'tqdm') "
        "or m.startswith('kltnet_jax.train')); print(bad); sys.exit(1 if bad else 0)"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
