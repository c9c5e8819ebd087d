"""Batches built ahead of the training step in a background thread.

``fit`` asks for ``batch_fn(s)`` in order; building one (decoding frames, loading cached flows,
copying to the devices) is host work that would otherwise sit between two device steps.  The
thread runs at most ``depth`` batches ahead, so memory stays bounded, and because ``batch_fn`` is a
function of the step alone, prefetching changes nothing about what a step sees.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable, Iterator
from typing import Any

_DONE = object()


class Prefetcher:
    """Iterates ``make(s)`` for ``s`` in ``range(start, stop)``, computed ``depth`` steps ahead.

    ``depth == 0`` computes each batch on demand in the caller's thread.  An exception raised by
    ``make`` is re-raised by the iteration at the step it belongs to.  ``close()`` (or leaving a
    ``with`` block) stops the thread without waiting for the rest of the range.
    """

    def __init__(self, make: Callable[[int], Any], start: int, stop: int, depth: int = 2):
        if depth < 0:
            raise ValueError(f"prefetch depth must be >= 0, got {depth}")
        self._make, self._start, self._stop, self._depth = make, start, stop, depth
        self._queue: queue.Queue = queue.Queue(maxsize=max(depth, 1))
        self._stop_event = threading.Event()
        self._thread: threading.Thread | None = None

    def _run(self) -> None:
        for s in range(self._start, self._stop):
            try:
                item = (s, self._make(s), None)
            except BaseException as e:  # handed to the consumer, who raises it
                item = (s, None, e)
            while not self._stop_event.is_set():
                try:
                    self._queue.put(item, timeout=0.1)
                    break
                except queue.Full:
                    continue
            if self._stop_event.is_set() or item[2] is not None:
                return
        self._queue.put((None, _DONE, None))

    def __iter__(self) -> Iterator[tuple[int, Any]]:
        if self._depth == 0:
            for s in range(self._start, self._stop):
                yield s, self._make(s)
            return
        self._thread = threading.Thread(target=self._run, name="fit-prefetch", daemon=True)
        self._thread.start()
        while True:
            s, batch, err = self._queue.get()
            if err is not None:
                raise err
            if batch is _DONE:
                return
            yield s, batch

    def close(self) -> None:
        self._stop_event.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
