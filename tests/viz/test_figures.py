"""matplotlib figures: structure (axes, artists) and PNG output."""

from __future__ import annotations

import numpy as np
import pytest
from matplotlib.figure import Figure

from kltnet_jax.eval.metrics import precision_curve, temporal_errors
from kltnet_jax.viz import figures

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _errors(rng, lost_from=None):
    e = np.abs(rng.normal(0, 1.0, (10, 6))) * np.linspace(1, 3, 10)[:, None]
    if lost_from is not None:
        e[lost_from:, :4] = np.inf
    return e


def _saved(fig, path):
    out = figures.save_figure(fig, path)
    data = out.read_bytes()
    assert out == path and data[:8] == PNG_MAGIC and len(data) > 1000
    assert [p.name for p in path.parent.iterdir()] == [path.name]  # no temporary left behind


def test_precision_curve_figure(tmp_path, rng):
    """One line per method; accepts (thresholds, precision) pairs and metrics' dicts alike."""
    a, b = _errors(rng), _errors(rng, lost_from=5)
    fig = figures.precision_curve_figure({"kltnet": precision_curve(a), "klt": tuple(precision_curve(b).values())})
    assert isinstance(fig, Figure) and len(fig.axes) == 1
    ax = fig.axes[0]
    assert [l.get_label() for l in ax.get_lines()] == ["kltnet", "klt"]
    np.testing.assert_array_equal(ax.get_lines()[1].get_ydata(), precision_curve(b)["precision"])
    assert len(ax.get_legend().get_texts()) == 2
    _saved(fig, tmp_path / "out" / "precision.png")


def test_temporal_boxplot_figure(tmp_path, rng):
    """n_intervals x methods boxes; medians equal metrics.temporal_errors' (inf ranked, not dropped).

    Method "klt" loses 4 of 6 tracks from scored frame 6 on: its last two intervals' medians are
    lost observations, drawn at the top of the axis, and their lost share is written above them.
    """
    errs = {"kltnet": _errors(rng), "klt": _errors(rng, lost_from=6)}
    fig = figures.temporal_boxplot_figure(errs, n_intervals=5)
    ax = fig.axes[0]
    assert len(fig.axes) == 1 and len(ax.patches) == 2 * 5
    assert len(ax.get_xticklabels()) == 5 and ax.get_xticklabels()[0].get_text() == "1-2"
    medians = [l for l in ax.get_lines() if (l.get_gid() or "").startswith("median:")]
    assert len(medians) == 10
    got = np.array([m.get_ydata()[0] for m in medians]).reshape(2, 5)
    ref = np.stack([temporal_errors(e)["median"] for e in errs.values()])
    top = ax.get_ylim()[1] / 1.15
    np.testing.assert_allclose(got, np.where(np.isfinite(ref), ref, top))
    assert sum("lost" in t.get_text() for t in ax.texts) == 2
    _saved(fig, tmp_path / "temporal.png")


def test_temporal_boxplot_rejects_mismatched_frames(rng):
    with pytest.raises(ValueError, match="T-1"):
        figures.temporal_boxplot_figure({"a": _errors(rng), "b": _errors(rng)[:8]})


def test_ablation_bars_figure(tmp_path):
    """A bar per entry, in order, each labelled; a non-finite value keeps its (empty) bar as n/a."""
    table = {"unrolled": 0.41, "implicit": 0.52, "no weights": 0.66, "failed": float("nan")}
    fig = figures.ablation_bars_figure(table, "median error [px]")
    ax = fig.axes[0]
    assert len(fig.axes) == 1 and len(ax.patches) == 4
    assert [t.get_text() for t in ax.get_xticklabels()] == list(table)
    assert [t.get_text() for t in ax.texts] == ["0.41", "0.52", "0.66", "n/a"]
    assert ax.get_ylabel() == "median error [px]"
    _saved(fig, tmp_path / "ablation.png")


def test_save_figure_replaces_existing_file(tmp_path):
    path = tmp_path / "f.png"
    path.write_bytes(b"old")
    figures.save_figure(figures.ablation_bars_figure({"a": 1.0}, "x"), path)
    assert path.read_bytes()[:8] == PNG_MAGIC
