"""`kltnet demo` end to end on a tiny sequence with the shipped weights."""

from __future__ import annotations

import json

from kltnet_jax.cli import main
from kltnet_jax.viz import logged_entities


def test_demo_writes_every_artefact(tmp_path, capsys):
    out = tmp_path / "demo"
    main(["demo", "--out", str(out), "--frames", "10", "--width", "320", "--height", "240", "--max-features", "40"])
    printed = capsys.readouterr().out
    assert "| KLTNet |" in printed and "| OpenCV KLT |" in printed
    for name in ("precision_curve.png", "temporal_error.png", "metrics.json", "demo.rrd"):
        assert (out / name).stat().st_size > 0, name
    meta = json.loads((out / "metrics.json").read_text())
    for method in ("KLTNet", "OpenCV KLT"):
        r = meta["results"][method]
        assert r["n_tracks"] > 0 and 0.0 <= r["prec@5px"] <= 1.0
    # Accuracy floor of the shipped tracker (R6 + LK readout) on this fixed held-out sequence:
    # measured 80.3% within 1 px and 100% within 5 px on 2026-12-16 (the paper readout: far lower).
    assert meta["results"]["KLTNet"]["prec@1px"] >= 0.78
    assert meta["results"]["KLTNet"]["prec@5px"] >= 0.98
    ents = logged_entities(out / "demo.rrd")
    for suffix in ("image/rgb", "image/tracks", "image/weights", "trajectory", "points"):
        assert any(e.endswith(suffix) for e in ents), suffix
