"""Evaluation figures with matplotlib's object API (no pyplot state; the Agg canvas renders PNGs).

Each function returns a :class:`matplotlib.figure.Figure` with one Axes; :func:`save_figure`
writes it as PNG atomically (a half-written file never replaces a good one).  In a notebook with
the inline backend, a returned Figure displays as the cell's value.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Patch


def _new_figure(figsize: tuple[float, float]) -> tuple[Figure, Any]:
    fig = Figure(figsize=figsize, layout="constrained")
    FigureCanvasAgg(fig)  # attaches itself; savefig then never touches pyplot's backend choice
    return fig, fig.add_subplot()


def _as_curve(curve: Any) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(curve, Mapping):  # what kltnet_jax.eval.metrics.precision_curve returns
        return np.asarray(curve["thresholds"], float), np.asarray(curve["precision"], float)
    thresholds, precision = curve
    return np.asarray(thresholds, float), np.asarray(precision, float)


def precision_curve_figure(
    curves: Mapping[str, Any],
    *,
    title: str | None = None,
    figsize: tuple[float, float] = (5.0, 3.5),
) -> Figure:
    """One line per method: share of observations with error below each threshold (pixels).

    ``curves``: ``{name: (thresholds, precision)}``, or ``{name: precision_curve(errors)}`` (the
    metrics dict).  Precision is a share in ``[0, 1]``.
    """
    fig, ax = _new_figure(figsize)
    for k, (name, curve) in enumerate(curves.items()):
        thr, prec = _as_curve(curve)
        if thr.shape != prec.shape:
            raise ValueError(f"precision_curve_figure: {name!r} has {thr.shape} thresholds, {prec.shape} precisions")
        ax.plot(thr, prec, marker=".", color=f"C{k}", label=name)
    ax.set_xlabel("error threshold [px]")
    ax.set_ylabel("precision")
    ax.set_ylim(0.0, 1.02)
    ax.grid(True, alpha=0.3)
    if curves:
        ax.legend(loc="lower right")
    if title:
        ax.set_title(title)
    return fig


def _box_stats(values: np.ndarray, cap: float) -> dict[str, Any]:
    """Box statistics with lost observations (``inf``) ranked above every finite error.

    Quartiles and median use the ``inverted_cdf`` rule, as ``metrics.temporal_errors`` does, so the
    boxes show the same numbers as the tables.  Statistics that are ``inf`` (more than that share
    lost) are drawn at ``cap``, the top of the axis.  Whiskers: the most extreme finite errors
    within 1.5 IQR of the box, or ``cap`` when the box reaches the lost observations.
    """
    v = np.asarray(values, float).reshape(-1)
    if v.size == 0:
        return dict(med=np.nan, q1=np.nan, q3=np.nan, whislo=np.nan, whishi=np.nan, fliers=[])
    q1, med, q3 = np.quantile(v, [0.25, 0.5, 0.75], method="inverted_cdf")
    finite = v[np.isfinite(v)]
    if np.isfinite(q3):
        iqr = q3 - q1
        lo = finite[finite >= q1 - 1.5 * iqr].min()
        inside = finite[finite <= q3 + 1.5 * iqr]
        hi = inside.max() if inside.size else q3
    else:
        lo = finite.min() if finite.size else cap
        hi = cap
    clip = lambda x: float(min(x, cap))
    return dict(med=clip(med), q1=clip(q1), q3=clip(q3), whislo=clip(lo), whishi=clip(hi), fliers=[])


def temporal_boxplot_figure(
    errors_by_method: Mapping[str, np.ndarray],
    n_intervals: int = 5,
    *,
    title: str | None = None,
    figsize: tuple[float, float] = (7.0, 3.5),
) -> Figure:
    """Box plots of the tracking error per time interval, one box per method in each interval.

    ``errors_by_method``: ``{name: errors (T-1, P)}`` as ``metrics.tracking_errors`` returns them
    (frames 1..T-1, pixels; all methods over the same frames).  Frames are split into
    ``n_intervals`` equal intervals with ``np.array_split``, as ``metrics.temporal_errors`` does.

    Lost tracks (``inf``) are not dropped -- dropping them would flatter a tracker that loses the
    hard features -- but ranked above every finite error (see :func:`_box_stats`): a box part that
    falls among lost observations is drawn up to the top of the axis (the largest finite error
    shown, plus a margin), and the share lost in that interval is printed above each box that has
    any.  No outlier markers are drawn.
    """
    names = list(errors_by_method)
    errs = [np.asarray(errors_by_method[n], float) for n in names]
    if not errs:
        raise ValueError("temporal_boxplot_figure: no methods given")
    n_frames = errs[0].shape[0]
    for n, e in zip(names, errs):
        if e.ndim != 2 or e.shape[0] != n_frames:
            raise ValueError(
                f"temporal_boxplot_figure: {n!r} errors must be (T-1, P) with T-1 = {n_frames}, got {e.shape}"
            )
    if n_frames < n_intervals:
        raise ValueError(f"temporal_boxplot_figure: need at least {n_intervals} scored frames, got {n_frames}")
    chunks = np.array_split(np.arange(n_frames), n_intervals)
    finite_all = np.concatenate([e[np.isfinite(e)] for e in errs])
    cap = 1.1 * float(finite_all.max()) if finite_all.size else 1.0

    fig, ax = _new_figure(figsize)
    n_m = len(names)
    width = 0.8 / n_m
    for k, (name, e) in enumerate(zip(names, errs)):
        stats, positions = [], []
        for i, c in enumerate(chunks):
            stats.append(_box_stats(e[c], cap))
            positions.append(i - 0.4 + width * (k + 0.5))
        art = ax.bxp(
            stats,
            positions=positions,
            widths=0.85 * width,
            patch_artist=True,
            showfliers=False,
            manage_ticks=False,
            medianprops=dict(color="black"),
        )
        for box in art["boxes"]:
            box.set_facecolor(f"C{k}")
            box.set_alpha(0.8)
        for line in art["medians"]:
            line.set_gid(f"median:{name}")  # lets callers (and tests) find them among the lines
        for i, c in enumerate(chunks):
            v = e[c].reshape(-1)
            lost = float(np.mean(~np.isfinite(v))) if v.size else 0.0
            if lost > 0:
                ax.text(positions[i], cap, f"{100 * lost:.0f}%\nlost", ha="center", va="bottom", fontsize=6)
    handles = [Patch(color=f"C{k}", label=n) for k, n in enumerate(names)]
    if any(np.isinf(e).any() for e in errs):
        handles.append(ax.axhline(cap, color="grey", linestyle=":", linewidth=1, label="lost (inf)"))
    ax.set_xticks(np.arange(n_intervals))
    # frame indices of the sequence (scored frames start at 1), stop inclusive
    ax.set_xticklabels([f"{c[0] + 1}-{c[-1] + 1}" for c in chunks])
    ax.set_xlim(-0.5, n_intervals - 0.5)
    ax.set_ylim(0.0, cap * 1.15)
    ax.set_xlabel("frames")
    ax.set_ylabel("tracking error [px]")
    ax.grid(True, axis="y", alpha=0.3)
    ax.legend(handles=handles, loc="upper left")
    if title:
        ax.set_title(title)
    return fig


def ablation_bars_figure(
    table: Mapping[str, float],
    ylabel: str,
    *,
    title: str | None = None,
    fmt: str = "{:.3g}",
    figsize: tuple[float, float] | None = None,
) -> Figure:
    """One bar per table entry (in the table's order), its value written above it.

    Non-finite values (a variant that failed, a metric that does not apply) get an empty bar
    labelled ``n/a`` rather than disappearing, so the set of variants stays visible.
    """
    names = list(table)
    values = np.array([float(table[n]) for n in names], float)
    finite = np.isfinite(values)
    if figsize is None:
        figsize = (max(3.0, 0.8 * len(names) + 1.5), 3.5)
    fig, ax = _new_figure(figsize)
    bars = ax.bar(np.arange(len(names)), np.where(finite, values, 0.0), color=[f"C{k}" for k in range(len(names))])
    ax.bar_label(bars, labels=[fmt.format(v) if f else "n/a" for v, f in zip(values, finite)], fontsize=8)
    ax.set_xticks(np.arange(len(names)))
    # tilt labels once they would collide: many bars, or names longer than a bar is wide
    tilt = len(names) > 4 or max((len(n) for n in names), default=0) > 10
    ax.set_xticklabels(names, rotation=25 if tilt else 0, ha="right" if tilt else "center")
    ax.set_ylabel(ylabel)
    ax.margins(y=0.15)
    ax.grid(True, axis="y", alpha=0.3)
    if title:
        ax.set_title(title)
    return fig


def save_figure(fig: Figure, path: str | os.PathLike, *, dpi: int = 150) -> Path:
    """Write ``fig`` as PNG to ``path`` atomically (temporary file in the same folder, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            fig.savefig(f, format="png", dpi=dpi)
        os.chmod(tmp, 0o644)  # mkstemp's 0600 would otherwise survive the rename
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path
