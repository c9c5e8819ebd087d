"""Markdown tables for notebooks and reports: one format per column, the best value of a column in bold.

In a notebook, ``IPython.display.Markdown(markdown_table(...))`` renders the table.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, Literal

import numpy as np

Best = Literal["min", "max"]


def _number(v: Any) -> float | None:
    """``v`` as a float when it is a real number (Python or NumPy; bools are not numbers here)."""
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)):
        return None
    return float(v)


def format_cell(v: Any, fmt: str | None = None) -> str:
    """One table cell as text.

    ``None`` and NaN read ``n/a``, infinities ``inf`` / ``-inf``; other numbers go through
    ``fmt.format`` (``"{:.3f}"``, ``"{:.1%}"``, ...; ``None``: ``str``), anything else through
    ``str``.  A ``|`` in the text is escaped so that it cannot split the cell.
    """
    x = _number(v)
    if v is None or (x is not None and math.isnan(x)):
        text = "n/a"
    elif x is not None and math.isinf(x):
        text = "inf" if x > 0 else "-inf"
    elif x is not None and fmt is not None:
        text = fmt.format(v)
    else:
        text = str(v)
    return text.replace("|", r"\|")


def markdown_table(
    header: Sequence[str],
    rows: Sequence[Sequence[Any]],
    *,
    formats: Sequence[str | None] | None = None,
    best: Sequence[Best | None] | None = None,
) -> str:
    """A markdown (GitHub pipe) table, one line per row.

    ``header``: the column titles; ``rows``: one sequence of cell values per row, as long as the
    header.  ``formats``: per column, the format of its numeric cells (see :func:`format_cell`;
    ``None``: ``str``).  ``best``: per column, ``"min"`` or ``"max"`` to set the cells holding the
    column's smallest or largest finite number in bold (every cell on a tie), or ``None``.  A
    column with fewer than two distinct finite numbers has no best value and no bold.
    """
    n = len(header)
    formats = [None] * n if formats is None else list(formats)
    best = [None] * n if best is None else list(best)
    if len(formats) != n or len(best) != n:
        raise ValueError(f"markdown_table: {n} columns, but {len(formats)} formats and {len(best)} best entries")
    rows = [list(r) for r in rows]
    for i, r in enumerate(rows):
        if len(r) != n:
            raise ValueError(f"markdown_table: row {i} has {len(r)} cells for {n} columns")
    targets: list[float | None] = []
    for j, b in enumerate(best):
        if b not in (None, "min", "max"):
            raise ValueError(f"markdown_table: best[{j}] must be 'min', 'max' or None, got {b!r}")
        finite = {x for x in (_number(r[j]) for r in rows) if x is not None and math.isfinite(x)}
        targets.append(None if b is None or len(finite) < 2 else (min(finite) if b == "min" else max(finite)))

    def cell(v: Any, j: int) -> str:
        text = format_cell(v, formats[j])
        return f"**{text}**" if targets[j] is not None and _number(v) == targets[j] else text

    lines = ["| " + " | ".join(format_cell(h) for h in header) + " |", "|" + "---|" * n]
    lines += ["| " + " | ".join(cell(v, j) for j, v in enumerate(r)) + " |" for r in rows]
    return "\n".join(lines)
