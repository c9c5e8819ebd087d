"""Exported weights: one flax msgpack file beside a JSON sidecar (same stem) that says how they
were made (command, seed, steps, wall time, machine) and holds the SHA-256 of the weights."""

from __future__ import annotations

import datetime
import hashlib
import json
import os
import platform
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import flax
import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np

from ._json import jsonable


def machine_info() -> dict[str, Any]:
    """Where a run happened: enough to interpret its wall time."""
    dev = jax.devices()[0]
    return {
        "hostname": platform.node(),
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "jax_backend": jax.default_backend(),
        "device_kind": dev.device_kind,
        "jax": jax.__version__,
        "flax": flax.__version__,
    }


def param_count(params) -> int:
    return int(sum(np.size(x) for x in jax.tree.leaves(params)))


def metadata_path(path: str | os.PathLike) -> Path:
    """The JSON sidecar of an exported weights file: same stem, ``.json`` suffix."""
    return Path(path).with_suffix(".json")


def _write_sidecar(path: Path | str | os.PathLike, meta: Mapping[str, Any]) -> Path:
    """The JSON sidecar of weights ``path``, written to a temporary name first."""
    side = metadata_path(path)
    tmp = side.with_name(side.name + ".tmp")
    tmp.write_text(json.dumps(jsonable(meta), indent=2, sort_keys=True) + "\n")
    os.replace(tmp, side)
    return side


def save_params(path: str | os.PathLike, params, metadata: Mapping[str, Any] | None = None) -> Path:
    """Export ``params`` to one msgpack file plus a JSON sidecar; returns the sidecar's path.

    ``metadata`` should carry how the weights were made (``command``, ``seed``, ``steps``,
    ``wall_time_s``; ``kltnet_jax.train.run_summary(workdir)`` collects most of it); the format,
    parameter count, SHA-256 of the weights file, creation time and ``machine_info()`` are added.
    Both files are written to a temporary name first, so a crash never leaves half a file.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = flax.serialization.to_bytes(jax.device_get(params))
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)
    meta = {
        "format": "flax.serialization msgpack",
        "file": path.name,
        "sha256": hashlib.sha256(data).hexdigest(),
        "param_count": param_count(params),
        "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "machine": machine_info(),
        **dict(metadata or {}),
    }
    return _write_sidecar(path, meta)


def update_params_metadata(path: str | os.PathLike, fields: Mapping[str, Any]) -> Path:
    """Add or replace ``fields`` in the JSON sidecar of exported weights (numbers measured on them
    after the export, e.g. a calibrated gain); the weights file and its SHA-256 stay as they are.
    Written to a temporary name first, like ``save_params``."""
    return _write_sidecar(path, {**read_params_metadata(path), **dict(fields)})


def read_params_metadata(path: str | os.PathLike) -> dict[str, Any]:
    """The JSON sidecar of an exported weights file."""
    side = metadata_path(path)
    if not side.exists():
        raise FileNotFoundError(f"{side}: the metadata sidecar of {Path(path).name} is missing")
    return json.loads(side.read_text())


def load_exported_params(path: str | os.PathLike, target=None):
    """The parameters of an exported ``.msgpack`` file, as nested dicts of arrays, or restored into
    the structure and dtypes of ``target`` (an example parameter tree)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: not an exported weights file")
    data = path.read_bytes()
    if target is None:
        return jax.tree.map(jnp.asarray, flax.serialization.msgpack_restore(data))
    return jax.tree.map(jnp.asarray, flax.serialization.from_bytes(target, data))
