"""experiments.real_pairs (its ground truth) and experiments.heldout (one tiny dataset)."""

from __future__ import annotations

import json

import numpy as np

import data_gen as dg
from experiments import heldout, real_pairs


def test_photometric_pairs_have_the_homography_as_ground_truth():
    """Where the (unchanged) second image is sampled at the mapped position it shows the first
    image's value there: the GT is the warp, and the change is applied on top of it."""
    import cv2

    got = {name: (f0, f1, gt) for name, f0, f1, gt in real_pairs.pairs(0)}
    assert set(got) == {"motorcycle"} | {f"{p}/{c}" for p in real_pairs.PHOTOS for c in real_pairs.CHANGES}
    assert not {"astronaut", "coffee", "rocket"} & set(real_pairs.PHOTOS)
    f0, f1, gt = got["camera/none"]
    rng = np.random.default_rng(0)
    p = np.stack([rng.uniform(40, 470, 200), rng.uniform(40, 470, 200)], -1)
    q, known = gt(p)
    assert known.all() and np.abs(q - p).max() < 15
    a = np.array([cv2.getRectSubPix(f0.astype(np.float32), (1, 1), tuple(x))[0, 0] for x in p])
    b = np.array([cv2.getRectSubPix(f1.astype(np.float32), (1, 1), tuple(x))[0, 0] for x in q])
    assert np.median(np.abs(a - b)) < 3.0  # bicubic warp + bilinear reads of an 8-bit photograph
    _, f1_ill, _ = got["camera/illumination"]
    assert f1_ill.mean() < 0.7 * f1.mean()


def test_heldout_scores_the_tracker_beside_klt(tmp_path):
    data = tmp_path / "debug"
    dg.write_dataset(data, dg.preset("debug", sequences=1, frames=6), "debug")
    res = heldout.run(heldout.Args(data=(data,), out=tmp_path / "out"))
    rows = res["sets"]["debug"]
    assert set(rows) == {"kltnet", "klt"} and rows["kltnet"]["sequences"] == 1
    for v in rows.values():
        assert 0.0 <= v["prec@1px"] <= v["prec@3px"] <= 1.0
    md = heldout.table(res)
    assert "| debug | kltnet | 1 |" in md
    json.dumps(res)
