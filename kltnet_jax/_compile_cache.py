"""JAX's persistent compilation cache for the ``kltnet`` commands, and counters of what compiled.

XLA:CPU compiles the tracker's per-frame step in several seconds; with the cache on, a second
``kltnet demo`` / ``kltnet track`` start (any process, same JAX version and machine) loads the
executables instead.  The commands turn it on by default in a user cache folder
(``$XDG_CACHE_HOME/kltnet_jax/jax``, else ``~/.cache/kltnet_jax/jax``); ``KLTNET_JAX_CACHE_DIR``
names another folder, or switches it off with ``off`` (also ``0``, ``none``, ``false``).  A folder
set through JAX's own ``JAX_COMPILATION_CACHE_DIR`` is left as it is.  Library users (notebooks)
opt in with :func:`enable_compilation_cache`.

JAX can only cache what it can serialise: programs with host callbacks (``jax.pure_callback``,
``io_callback``, ``jax.debug.print``) are compiled every time.  The tracker, the flow net and the
refiner contain none.
"""

from __future__ import annotations

import os
import threading
from pathlib import Path

import jax

ENV_VAR = "KLTNET_JAX_CACHE_DIR"
_OFF = frozenset({"off", "0", "none", "false", "no"})

_BACKEND_COMPILE = "/jax/core/compile/backend_compile_duration"  # fires for compiles *and* cache loads
_CACHE_HIT = "/jax/compilation_cache/cache_hits"


def default_cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "kltnet_jax" / "jax"


def enable_compilation_cache(path: str | Path | None = None) -> Path | None:
    """Turn on JAX's persistent compilation cache (before the first compilation of the process;
    JAX decides once whether a process uses it).  Returns the folder in use, or None when
    ``KLTNET_JAX_CACHE_DIR`` switches it off.  Every program is cached, however fast it compiled
    (JAX's default skips those under 1 s; the tracker's small helpers would then recompile)."""
    current = jax.config.jax_compilation_cache_dir
    if path is None:
        env = os.environ.get(ENV_VAR)
        if env is not None and env.strip().lower() in _OFF:
            return None
        if current and not env:
            return Path(current)  # the user's own JAX setting wins
        path = Path(env) if env else default_cache_dir()
    path = Path(path).expanduser()
    path.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path


class _Counters:
    def __init__(self):
        self.lock = threading.Lock()
        self.programs = 0
        self.seconds = 0.0
        self.hits = 0
        jax.monitoring.register_event_duration_secs_listener(self._duration)
        jax.monitoring.register_event_listener(self._event)

    def _duration(self, event: str, duration: float, **_):
        if event == _BACKEND_COMPILE:
            with self.lock:
                self.programs += 1
                self.seconds += duration

    def _event(self, event: str, **_):
        if event == _CACHE_HIT:
            with self.lock:
                self.hits += 1


_counters: _Counters | None = None
_counters_lock = threading.Lock()


def compile_counts() -> dict[str, float]:
    """Since the first call of this function in the process: ``programs`` (XLA executables
    obtained), ``cache_hits`` (of those, loaded from the persistent cache), ``compiled``
    (``programs - cache_hits``: the real compilations) and ``seconds`` (spent obtaining them,
    loads included).  Call it once early to start counting."""
    global _counters
    with _counters_lock:
        if _counters is None:
            _counters = _Counters()
    c = _counters
    with c.lock:
        return {"programs": c.programs, "cache_hits": c.hits, "compiled": c.programs - c.hits, "seconds": c.seconds}
