"""Tables (markdown + CSV) and figures of a run, made from the per-row results on disk only, so a
resumed or partial run reports exactly what it has."""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path

import numpy as np

from kltnet_jax.viz.figures import (
    ablation_bars_figure,
    precision_curve_figure,
    save_figure,
    temporal_boxplot_figure,
)

from .configs import TABLES

# (column header, section of the row JSON, key, format)
COLUMNS: tuple[tuple[str, str, str, str], ...] = (
    ("prec@1px", "tracking", "prec@1px", "{:.3f}"),
    ("prec@2px", "tracking", "prec@2px", "{:.3f}"),
    ("prec@3px", "tracking", "prec@3px", "{:.3f}"),
    ("prec@5px", "tracking", "prec@5px", "{:.3f}"),
    ("AP (TAP-Vid)", "tracking", "ap_tapvid", "{:.3f}"),
    ("median short [px]", "tracking", "median_first", "{:.3f}"),
    ("median long [px]", "tracking", "median_last", "{:.3f}"),
    ("survival", "tracking", "survival_final", "{:.3f}"),
    ("tri rel err, W=I", "triangulation", "identity/rel_err_median", "{:.4f}"),
    ("tri rel err, W", "triangulation", "weighted/rel_err_median", "{:.4f}"),
    ("tri rel err, W+rej", "triangulation", "weighted_rej/rel_err_median", "{:.4f}"),
    ("PnP rot [deg], W=I", "pnp", "identity/rot_deg_median", "{:.4f}"),
    ("PnP rot [deg], W", "pnp", "weighted/rot_deg_median", "{:.4f}"),
    ("PnP rot [deg], W+rej", "pnp", "weighted_rej/rot_deg_median", "{:.4f}"),
    ("PnP trans, W=I", "pnp", "identity/trans_median", "{:.4f}"),
    ("PnP trans, W", "pnp", "weighted/trans_median", "{:.4f}"),
    ("PnP trans, W+rej", "pnp", "weighted_rej/trans_median", "{:.4f}"),
    ("tracks", "tracking", "n_tracks", "{:d}"),
    ("PnP frames", "pnp", "n", "{:d}"),
)


def _value(result: dict, section: str, key: str):
    return result.get(section, {}).get(key, float("nan"))


def _fmt(v, fmt: str) -> str:
    if isinstance(v, float) and not math.isfinite(v):
        return "n/a" if math.isnan(v) else "inf"
    return fmt.format(v)


def write_tables(out: Path, results: dict[str, dict]) -> Path:
    """``tables.md`` (every table with rows that have results) and ``<table>.csv`` per table."""
    md = ["# Ablation results", ""]
    for table, names in TABLES.items():
        names = [n for n in names if n in results]
        if not names:
            continue
        header = ["row", "label"] + [c[0] for c in COLUMNS]
        md += [f"## {table}", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        buf = io.StringIO()
        w = csv.writer(buf)
        w.writerow(["row", "label"] + [f"{c[1]}:{c[2]}" for c in COLUMNS])
        for n in names:
            r = results[n]
            vals = [_value(r, s, k) for _, s, k, _ in COLUMNS]
            md.append("| " + " | ".join([n, r["label"]] + [_fmt(v, c[3]) for v, c in zip(vals, COLUMNS)]) + " |")
            w.writerow([n, r["label"]] + vals)
        md.append("")
        (out / f"{table}.csv").write_text(buf.getvalue())
    md += [
        "Tracking: share of observations within 1/2/3/5 px, TAP-Vid average precision, median error",
        "in the first (short) and last (long) fifth of the frames, share of tracks alive at the end.",
        "Estimator proxy (kltnet_jax.eval.proxy): median 3-D error of points triangulated with GT",
        "poses relative to their distance, and median per-frame PnP pose error, with W = I, the",
        "predicted W, and the predicted W after rejecting observations of low normalised scale.",
        "",
    ]
    path = out / "tables.md"
    path.write_text("\n".join(md))
    return path


def write_figures(out: Path, results: dict[str, dict], errors: dict[str, np.ndarray]) -> list[Path]:
    """Precision curves, temporal box plots and estimator-proxy bars of the rows that exist."""
    fig_dir = out / "figures"
    paths = []
    curve_rows = [n for n in ("KLT", "KLT-FB", "DIS", "R1", "R2", "R3", "R4", "R5", "R6", "P-two") if n in results]
    if curve_rows:
        curves = {n: results[n]["tracking"]["precision_curve"] for n in curve_rows}
        paths.append(
            save_figure(
                precision_curve_figure(curves, title="Tracking precision (held-out)"), fig_dir / "precision_curve.png"
            )
        )
    box_rows = [n for n in ("KLT", "R1", "R2", "R6", "P-two") if n in errors]
    if box_rows:
        fig = temporal_boxplot_figure({n: errors[n] for n in box_rows}, title="Tracking error per interval")
        ax = fig.axes[0]
        ax.set_ylabel("error [px]")
        paths.append(save_figure(fig, fig_dir / "temporal_boxplot.png"))
    for section, key, ylabel, name in (
        ("triangulation", "weighted_rej/rel_err_median", "median relative 3-D error", "proxy_triangulation.png"),
        ("pnp", "weighted_rej/rot_deg_median", "median PnP rotation error [deg]", "proxy_pnp.png"),
    ):
        rows = [n for n in ("KLT", "R1", "R2", "R3", "R4", "R5", "R6") if n in results]
        if rows:
            bars = {n: _value(results[n], section, key) for n in rows}
            fig = ablation_bars_figure(bars, ylabel, title="Estimator proxy, predicted W + rejection")
            paths.append(save_figure(fig, fig_dir / name))
    rows = [n for n in TABLES["tracks"] if n in results]
    if rows:
        bars = {n: _value(results[n], "pnp", "weighted_rej/rot_deg_median") for n in rows}
        paths.append(
            save_figure(
                ablation_bars_figure(bars, "median PnP rotation error [deg]", title="Number of tracks"),
                fig_dir / "proxy_tracks.png",
            )
        )
    return paths
