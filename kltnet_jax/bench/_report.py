"""Benchmark rows, the printed table and the JSON file every `kltnet bench` section shares."""

from __future__ import annotations

import dataclasses
import json
import platform
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax


@dataclasses.dataclass(frozen=True)
class Row:
    """One measured quantity.  ``ratio_to`` names the row (same section, same run) it is compared to."""

    section: str
    name: str
    value: float
    unit: str
    ratio_to: str | None = None
    ratio: float | None = None
    notes: str = ""


def device_info() -> dict[str, Any]:
    dev = jax.devices()[0]
    return {
        "backend": jax.default_backend(),
        "device": f"{dev.platform}:{getattr(dev, 'device_kind', '')}",
        "device_count": jax.device_count(),
        "cpu_count": __import__("os").cpu_count(),
        "machine": platform.machine(),
        "processor": platform.processor() or platform.machine(),
        "python": platform.python_version(),
        "jax": jax.__version__,
    }


# ``--quick`` (the tests, smoke runs) checks that every row is produced, not what it measures:
# one warm-up and one timed call per row.
QUICK_TIMING = {"repeats": 1, "min_time": 0.0}


def time_fn(fn: Callable[[], Any], *, repeats: int = 5, min_time: float = 0.2) -> float:
    """Median seconds per call of ``fn`` (which must block until its result is ready)."""
    fn()  # warm-up (compilation happens outside the timed calls)
    samples = []
    for _ in range(repeats):
        n, t0 = 0, time.perf_counter()
        while True:
            fn()
            n += 1
            dt = time.perf_counter() - t0
            if dt >= min_time:
                break
        samples.append(dt / n)
    samples.sort()
    return samples[len(samples) // 2]


def with_ratios(rows: list[Row]) -> list[Row]:
    """Fill ``ratio = value / value(ratio_to)`` for rows that name a baseline in their section."""
    by_key = {(r.section, r.name): r for r in rows}
    out = []
    for r in rows:
        if r.ratio_to is not None and (r.section, r.ratio_to) in by_key:
            base = by_key[(r.section, r.ratio_to)].value
            r = dataclasses.replace(r, ratio=(r.value / base) if base else float("nan"))
        out.append(r)
    return out


def format_table(rows: list[Row], info: dict[str, Any]) -> str:
    head = f"device: {info['device']}  backend: {info['backend']}  cores: {info['cpu_count']}  jax {info['jax']}"
    cols = ["section", "name", "value", "unit", "ratio", "vs", "notes"]
    table = [cols]
    for r in rows:
        table.append(
            [
                r.section,
                r.name,
                f"{r.value:.4g}",
                r.unit,
                "" if r.ratio is None else f"{r.ratio:.3f}x",
                r.ratio_to or "",
                r.notes,
            ]
        )
    widths = [max(len(row[i]) for row in table) for i in range(len(cols))]
    lines = [head]
    for k, row in enumerate(table):
        lines.append("  ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip())
        if k == 0:
            lines.append("  ".join("-" * w for w in widths))
    return "\n".join(lines)


def write_report(rows: list[Row], path: Path | None) -> str:
    rows = with_ratios(rows)
    info = device_info()
    text = format_table(rows, info)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        payload = {
            "info": info,
            "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            # Each row names where it ran, so rows pasted elsewhere keep their context.
            "rows": [
                {
                    **dataclasses.asdict(r),
                    "device": info["device"],
                    "backend": info["backend"],
                    "device_count": info["device_count"],
                }
                for r in rows
            ],
        }
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(json.dumps(payload, indent=2))
        tmp.replace(path)
    return text
