"""Arrays computed once and kept on disk (flow caches, decoded clips)."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import numpy as np


def cached_array(path: str | Path, compute: Callable[[], np.ndarray]) -> np.ndarray:
    """``np.load(path)`` if it holds a readable array, else ``compute()`` saved to ``path``.

    A torn or unreadable file (a crash mid-write by an older version, a full disk) is recomputed,
    never trusted.  The write goes to a per-process temporary name first and is renamed into
    place, so processes sharing a cache never see each other's half-written files."""
    path = Path(path)
    if path.exists():
        try:
            return np.load(path)
        except (ValueError, OSError, EOFError):
            path.unlink(missing_ok=True)
    value = np.asarray(compute())
    tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp.npy")
    np.save(tmp, value)
    tmp.replace(path)
    return value
