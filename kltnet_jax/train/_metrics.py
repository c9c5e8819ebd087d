"""JSON-lines metrics log of a run directory: one object per logged step, flushed per line.

Each line is ``{"step": s, <name>: <float>, ...}`` where ``s`` is the number of completed updates
(1-based: the line of the first update has ``step == 1``). Floats are written with ``repr``
precision so a rerun can be compared bit for bit; non-finite values are written as ``NaN`` /
``Infinity`` (Python's ``json`` extension), which ``read_metrics`` reads back.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

METRICS_FILE = "metrics.jsonl"


def read_metrics(path: str | os.PathLike) -> list[dict[str, Any]]:
    """All lines of a metrics file (or of ``<workdir>/metrics.jsonl``) as dicts; a torn last line
    (the process died mid-write) is skipped."""
    path = Path(path)
    if path.is_dir():
        path = path / METRICS_FILE
    if not path.exists():
        return []
    rows = []
    for line in path.read_text().splitlines():
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return rows


class MetricsWriter:
    """Appends metric lines to ``path``; ``truncate_after(step)`` drops lines of later steps.

    Truncation is what makes a resumed run's file equal an uninterrupted run's: lines written after
    the restored checkpoint (the steps that will be re-run) are removed before appending.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = None

    def truncate_after(self, step: int) -> int:
        """Keep only lines with ``step <= step``; returns how many lines were dropped."""
        self.close()
        if not self.path.exists():
            return 0
        lines = self.path.read_text().splitlines()
        kept = []
        for line in lines:
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                continue  # a torn line from a crash mid-write
            if isinstance(row, dict) and row.get("step", math.inf) <= step:
                kept.append(line)
        tmp = self.path.with_suffix(".jsonl.tmp")
        tmp.write_text("".join(line + "\n" for line in kept))
        # Atomic so a crash during truncation cannot lose the lines being kept.
        os.replace(tmp, self.path)
        return len(lines) - len(kept)

    def write(self, step: int, metrics: Mapping[str, float]) -> None:
        if self._f is None:
            self._f = open(self.path, "a")
        row = {"step": int(step), **{k: float(v) for k, v in metrics.items()}}
        self._f.write(json.dumps(row) + "\n")
        self._f.flush()

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
