"""Keep XLA:CPU's per-call buffers in glibc's heap instead of fresh ``mmap`` pages.

XLA:CPU allocates each executable's temporaries on every call (32.2 MiB for the tracker's step at
640x480 and 150 tracks).  glibc ``malloc`` serves a block above its ``mmap`` threshold with a fresh
``mmap`` and returns it with ``munmap`` on free, so every call touches ~8,200 new pages: ~8,500
page faults and 23-31 ms of kernel time per frame on a 2-core x86-64 machine (docs/log/benchmarks.md).
glibc raises the threshold by itself after such frees, but never above 32 MiB, and whether a
process reaches that state depended on its allocation history (a bimodal 27 vs 55 ms per frame
between processes).  :func:`tune_malloc` fixes the threshold at 512 MiB and keeps up to 1 GiB of
freed heap memory (``mallopt``), so the blocks are reused from call to call; the cost is that the
process keeps memory it freed.  It is process-wide: ``Tracker``, ``fit`` and the commands call it;
``KLTNET_JAX_MALLOC=off`` (also ``0``, ``none``, ``false``, ``no``) leaves ``malloc`` alone.  A
no-op where the C library is not glibc.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import os
import platform

ENV_VAR = "KLTNET_JAX_MALLOC"
_OFF = frozenset({"off", "0", "none", "false", "no"})
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD = 512 << 20
TRIM_THRESHOLD = 1 << 30


@functools.cache
def tune_malloc() -> bool:
    """Set glibc's ``mmap`` and trim thresholds (module docstring), once per process.  Returns
    whether they are set (False: switched off, not glibc, or ``mallopt`` refused)."""
    if os.environ.get(ENV_VAR, "").strip().lower() in _OFF:
        return False
    if platform.libc_ver()[0] != "glibc":
        return False
    name = ctypes.util.find_library("c") or "libc.so.6"
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD) == 1 and mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD) == 1
