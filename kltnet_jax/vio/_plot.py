"""Top-view (x-y) trajectory figure against ground truth, written as PNG.

Uses matplotlib's object API with the Agg canvas directly, so it neither needs a display nor
changes the process-wide pyplot backend.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np


def plot_top_view(
    path: str | Path,
    reference: tuple[np.ndarray, np.ndarray],
    estimates: Mapping[str, tuple[np.ndarray, np.ndarray]],
    *,
    title: str = "",
    dpi: int = 120,
) -> Path:
    """Write the x-y paths of ``estimates`` over the ``reference`` to the PNG ``path``.

    ``reference`` and each estimate are ``(t_s (N,), T_world_body (N, 4, 4))``; estimates are
    drawn as given (align them first, e.g. with ``ate(...).alignment``).  Returns ``path``.
    """
    # Imported here: the back end and the metrics do not need matplotlib loaded.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.0, 5.5), dpi=dpi)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    _, T_ref = reference
    T_ref = np.asarray(T_ref)
    ax.plot(T_ref[:, 0, 3], T_ref[:, 1, 3], "k--", lw=1.5, label="ground truth")
    ax.plot(T_ref[:1, 0, 3], T_ref[:1, 1, 3], "ko", ms=5)
    for name, (_, T) in estimates.items():
        T = np.asarray(T)
        ax.plot(T[:, 0, 3], T[:, 1, 3], lw=1.2, label=name)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png")
    return path
