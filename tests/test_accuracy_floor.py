"""The shipped default's held-out accuracy floor: a fixed held-out sequence (the `eval` preset,
seed 7, never trained on) and a bound just below what the default measured on it, beside OpenCV
KLT in the same test.  A change that costs the default accuracy fails here, not only in a table."""

from __future__ import annotations

import numpy as np
import pytest

import data_gen as dg
from kltnet_jax import Tracker
from kltnet_jax.eval import baselines, metrics

# Measured 2026-12-24 on a 2-core x86-64 CPU: the default 0.920 within 1 px, OpenCV KLT 0.793.
FLOOR_1PX = 0.90


@pytest.fixture(scope="module")
def heldout():
    cfg = dg.preset("eval", frames=24)
    seq = dg.generate_sequence(cfg.sequence, seed=np.random.SeedSequence([7, cfg.seed_salt, 1]))
    gt = dg.compute_tracks(seq, cfg.tracks)
    keep = gt.visible.all(0)
    return seq.frames, gt.tracks[:, keep], gt.visible[:, keep]


def test_the_default_keeps_its_held_out_accuracy(heldout):
    frames, tracks, visible = heldout
    assert tracks.shape[1] >= 50, "too few ground-truth tracks for a floor to mean anything"
    r = Tracker.pretrained().track(frames, tracks[0])
    ours = metrics.summarize(r.tracks, r.valid, tracks, visible)["prec@1px"]
    k = baselines.klt_track(frames, tracks[0])
    klt = metrics.summarize(k.tracks, k.valid, tracks, visible)["prec@1px"]
    assert ours >= FLOOR_1PX, (ours, klt)
    assert ours > klt, (ours, klt)
