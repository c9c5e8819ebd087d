"""The ``kltnet eval-flow`` report: :func:`evaluate_flow`'s dict as a markdown table and JSON."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from kltnet_jax.io import jsonable

_DATA = (("synthetic", "held-out synthetic", "synthetic"), ("motorcycle", "Middlebury motorcycle", "motorcycle"))
"""(result key, title in the summary lines, label in the table)."""


def _columns(grid: int) -> list[tuple[str, str]]:
    return [
        ("epe_all", "EPE all px"),
        ("epe_corners", "EPE corners"),
        ("epe_corners_median", "median corners"),
        ("corners_within_1px", "corners < 1 px"),
        ("epe_quarter", f"EPE 1/{grid} grid"),
        ("ms_per_pair", "ms/pair"),
    ]


def _labels(grid: int) -> dict[str, str]:
    return {
        "kltnet": "CoarseFlowNet",
        "dis": "OpenCV DIS",
        "farneback": "Farneback",
        "gt_quarter": f"GT block means at 1/{grid} res., upsampled",
    }


def _cell(col: str, v: float | None) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):  # nothing to average (no valid pixels or corners)
        return "n/a"
    if col == "corners_within_1px":
        return f"{100 * v:.0f}%"
    if col == "ms_per_pair":
        return f"{v:.1f}"
    # The 1/grid floor can be ~0.001 px: keep it distinguishable from exact 0.
    return f"{v:.2f}" if v >= 0.01 or v == 0 else f"{v:.1e}"


def format_markdown(result: dict[str, Any]) -> str:
    """The report as markdown: a header naming the weights, one line per data set, and a table
    with one row per data set and method (NaN or None shown as "n/a")."""
    w = result["weights"]
    grid = result["grid"]
    columns, labels = _columns(grid), _labels(grid)
    src = f"checkpoint step {w['step']} of {w['path']}" if w["source"] == "checkpoint" else w["path"]
    lines = [
        f"CoarseFlowNet weights: {src}, {w['iterations']} update iterations; "
        f"DIS preset {result['config']['dis_preset']}. "
        "EPE in full-resolution pixels (corners: GFTT on frame 0, valid GT).",
        "",
    ]
    for key, title, _ in _DATA:
        if key not in result:
            continue
        r = result[key]
        lines.append(
            f"- {title}: {r['pairs']} pair(s) at {r['size'][1]}x{r['size'][0]}, {r['valid_pixels']} valid px, "
            f"{r['corners']} corners, GT flow mean {r['mean_gt_flow']:.2f} px (= EPE of zero flow), "
            f"largest {r['max_gt_flow']:.1f} px"
        )
    lines += ["", "| data | method | " + " | ".join(c[1] for c in columns) + " |", "|---|---|" + "---:|" * len(columns)]
    for key, _, label in _DATA:
        if key not in result:
            continue
        rows = dict(result[key]["methods"])
        if "gt_quarter" in result[key]:
            rows["gt_quarter"] = result[key]["gt_quarter"]
        for name, m in rows.items():
            cells = [_cell(col, m[col]) for col, _ in columns]
            lines.append(f"| {label} | {labels.get(name, name)} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_report(result: dict[str, Any], out: Path) -> str:
    """Write ``result`` to ``out`` as JSON (standard JSON: NaN as null) and its markdown table
    beside it (suffix ``.md``); return the markdown."""
    record = jsonable(result, strict=True)
    text = format_markdown(record)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(record, indent=1))
    out.with_suffix(".md").write_text(text)
    return text
