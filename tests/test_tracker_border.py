"""Features at the image border (VINS-Mono keeps them to 1 px): the shipped tracker, online and
offline, on a photograph moving by a known sub-pixel translation."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import skimage.data

from kltnet_jax.ops import in_border
from kltnet_jax.tracker import Tracker, TrackerConfig

pytestmark = pytest.mark.xdist_group("tracker_border")

H, W = 128, 160
STEP = np.array([0.45, 0.3])  # px per frame, inward from the top-left corner


@pytest.fixture(scope="module")
def frames():
    """Crops of a larger photograph, so that what enters the view is real image, not padding."""
    big = skimage.data.camera().astype(np.float32)
    cx, cy = 200.0 + (W - 1) / 2, 150.0 + (H - 1) / 2
    out = [cv2.getRectSubPix(big, (W, H), (cx - STEP[0] * j, cy - STEP[1] * j)) for j in range(8)]
    return np.clip(np.rint(np.stack(out)), 0, 255).astype(np.uint8)


def test_a_corner_3px_from_the_edge_is_tracked_online_and_offline_alike(frames):
    # Detection to 1 px as VINS-Mono (the default detects where X0 is whole: TrackerConfig).
    tracker = Tracker.pretrained(config=TrackerConfig(capacity=80, min_distance=8, redetect=False, detect_border=1))
    state, out = tracker.init(frames[0])
    slots = np.flatnonzero(out.valid)
    p0 = out.positions[slots]
    edge = np.minimum.reduce([p0[:, 0], p0[:, 1], W - 1 - p0[:, 0], H - 1 - p0[:, 1]])
    near = np.flatnonzero(edge <= 3.0)
    assert len(near) >= 2, "detection must reach to 1 px from the border"
    assert edge.min() >= 1.0
    online = [p0]
    valid = [np.ones(len(slots), bool)]
    for f in frames[1:]:
        state, out = tracker.step(state, f)
        online.append(out.positions[slots])
        valid.append(out.valid[slots])
    online, valid = np.stack(online), np.stack(valid)
    res = tracker.track(frames, p0)
    np.testing.assert_array_equal(res.valid, valid)
    # The same computation on another slot count (80 online, 96 padded offline): float32 rounding.
    np.testing.assert_allclose(res.tracks[valid], online[valid], atol=1e-4, rtol=0)
    gt = p0[None] + STEP[None, None] * np.arange(len(frames))[:, None, None]
    err = np.linalg.norm(res.tracks - gt, axis=-1)
    # A near-edge corner lives while its true position is 1 px inside (corners at the
    # right and bottom edges move out), and lands on the true motion while it does.  Measured
    # (8-bit frames): at most 0.22 px for the corners within 3 px of the edge, median 0.045 px.
    # (Within tracking error of the 1 px line either outcome is right: the test leaves it out.)
    assert valid[:, near][in_border(gt[:, near], H, W, border=2)].all()
    assert not valid[:, near][~in_border(gt[:, near], H, W, border=0)].any()
    assert valid[-1, near].sum() >= 2
    assert np.max(err[valid[:, near].nonzero()[0], near[valid[:, near].nonzero()[1]]]) < 0.25
    assert np.median(err[-1][valid[-1]]) < 0.08


def test_default_detection_keeps_the_reference_patch_whole(frames):
    tracker = Tracker.pretrained(config=TrackerConfig(capacity=80, min_distance=8))
    assert tracker.detect_border == 16
    _, out = tracker.init(frames[0])
    p = out.positions[out.valid]
    assert len(p) > 10 and np.minimum.reduce([p[:, 0], p[:, 1], W - 1 - p[:, 0], H - 1 - p[:, 1]]).min() >= 16
