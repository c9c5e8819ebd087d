"""`kltnet probe-refiner` on the shipped weights, small: the report is complete and the shipped
default tracker (R6 weights + LK readout) meets the precision goals the probes define, where the
paper's readout on the same weights does not."""

from __future__ import annotations

import json

import numpy as np

from kltnet_jax.cli import main


def test_probe_refiner_shipped_default_meets_the_precision_goals(tmp_path, capsys):
    out = tmp_path / "probe.json"
    main(
        [
            "probe-refiner",
            "--sequences",
            "2",
            "--frames",
            "6",
            "--max-points",
            "40",
            "--images",
            "camera",
            "--image-shifts",
            "0",
            "0.5",
            "3.5",
            "--shifts",
            "-1",
            "0.5",
            "2",
            "--out",
            str(out),
        ]
    )
    rep = json.loads(out.read_text())
    assert out.with_suffix(".md").read_text().startswith("| probe |")
    assert "identical triplets" in capsys.readouterr().out
    assert rep["meta"]["refiner_config"]["lk_iterations"] > 0
    ident, step = rep["identical"], rep["one_step"]
    assert ident["n"] >= 10 and ident["median"] <= 0.05 and max(ident["std_x"], ident["std_y"]) <= 0.1
    assert step["n"] > 50 and step["refined"] <= min(step["coarse"], 0.15)
    for a in ("x", "y"):
        for s in (-1, 0.5, 2):
            assert abs(rep["shift"][f"{a}@{s:g}/gain"] - 1) < 0.1, (a, s)
    cam = rep["shifted_image"]["camera"]
    for s in (0, 0.5, 3.5):
        assert cam[f"kltnet@{s:g}"] <= max(0.1, 1.5 * cam[f"klt@{s:g}"]), s


def test_paper_readout_has_no_exact_zero():
    """The same R6 weights read out by FlowDec alone move aligned patches by a few tenths of a
    pixel (the floor the LK readout removes)."""
    import cv2
    import jax
    import jax.numpy as jnp
    import skimage.data

    from kltnet_jax.eval.probes import identical_triplets
    from kltnet_jax.ops import extract_patches
    from kltnet_jax.pretrained import load_refiner, pretrained_refiner

    img = skimage.data.camera()
    pts = cv2.goodFeaturesToTrack(img, 40, 0.01, 20).reshape(-1, 2)
    pts = pts[np.all((pts > 20) & (pts < 490), axis=1)]
    x, _ = extract_patches(jnp.asarray(img.astype(np.float32) / 255), jnp.asarray(pts), 31)
    out = {}
    for name in ("refiner_paper", "refiner"):
        path, ov = pretrained_refiner(name)
        model, params, _ = load_refiner(path, ov or None)
        out[name] = identical_triplets(jax.jit(lambda *a, m=model, p=params: m.apply(p, *a)), np.asarray(x))["median"]
    assert out["refiner_paper"] > 0.1
    assert out["refiner"] < 1e-3
