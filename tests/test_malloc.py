"""glibc's thresholds (kltnet_jax._malloc): a block larger than glibc's own mmap ceiling is reused
from the heap instead of being faulted in afresh on every allocation."""

from __future__ import annotations

import os
import platform
import subprocess
import sys

import pytest

from kltnet_jax import _malloc

# A fresh process per case: mallopt is process-wide, and a test process's heap history is unknown.
_CHILD = r"""
import ctypes, resource, sys
from kltnet_jax._malloc import tune_malloc
print(int(tune_malloc()), int(tune_malloc()))
libc = ctypes.CDLL("libc.so.6")
libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, [ctypes.c_size_t]
libc.free.argtypes = [ctypes.c_void_p]
size = 48 << 20  # above glibc's dynamic mmap ceiling (32 MiB on 64-bit), like XLA's 32.2 MiB temp + more
def cycle():
    p = libc.malloc(size)
    ctypes.memset(p, 1, size)  # touch every page, as XLA's kernels do
    libc.free(p)
cycle()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(5):
    cycle()
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""

glibc = pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="mallopt is glibc's")


def _child(setting: str | None) -> tuple[list[int], int]:
    env = {k: v for k, v in os.environ.items() if k != _malloc.ENV_VAR}
    if setting is not None:
        env[_malloc.ENV_VAR] = setting
    out = subprocess.run(
        [sys.executable, "-c", _CHILD], env=env, check=True, capture_output=True, text=True, timeout=120
    ).stdout.split("\n")
    return [int(x) for x in out[0].split()], int(out[1])


@glibc
def test_tuned_heap_reuses_large_blocks_where_glibc_alone_faults_them_in():
    (set_first, set_again), tuned_faults = _child(None)
    assert (set_first, set_again) == (1, 1)
    (off_first, _), plain_faults = _child("off")
    assert off_first == 0
    pages = 5 * (48 << 20) // os.sysconf("SC_PAGE_SIZE")
    # glibc alone: every cycle mmaps the block afresh (faults ~ pages, fewer with transparent huge
    # pages); tuned: the freed block stays in the heap and its pages stay mapped.
    assert plain_faults > pages // 600, plain_faults
    assert tuned_faults < plain_faults // 20, (tuned_faults, plain_faults)


@pytest.mark.parametrize("value", ["off", "0", "None", "false", "no"])
def test_environment_switches_it_off(value):
    (first, again), _ = _child(value)
    assert (first, again) == (0, 0)
