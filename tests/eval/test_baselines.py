"""Classical baselines on a tiny sequence with known motion (a translating texture)."""

import cv2
import numpy as np
import pytest
import skimage.data

from kltnet_jax.eval import baselines


def _translating_sequence(T=6, shift=(1.3, -0.7), size=(120, 160)):
    base = cv2.resize(skimage.data.camera(), (400, 300), interpolation=cv2.INTER_AREA)
    H, W = size
    frames, offsets = [], []
    for j in range(T):
        dx, dy = shift[0] * j, shift[1] * j
        # Content moves by (+dx, +dy): frame_j(p) = base(p - d + origin).
        M = np.array([[1, 0, dx - 100.0], [0, 1, dy - 80.0]])
        frames.append(cv2.warpAffine(base, M, (W, H), flags=cv2.INTER_CUBIC))
        offsets.append((dx, dy))
    return np.stack(frames), np.array(offsets)


@pytest.mark.parametrize("fb", [False, True])
def test_klt_tracks_translation(fb):
    frames, offsets = _translating_sequence()
    p0 = cv2.goodFeaturesToTrack(frames[0], 40, 0.01, 8).reshape(-1, 2)
    p0 = p0[(p0[:, 0] > 20) & (p0[:, 0] < 140) & (p0[:, 1] > 20) & (p0[:, 1] < 100)]
    res = baselines.klt_track(frames, p0, forward_backward=fb)
    assert res.tracks.shape == (6, len(p0), 2) and res.weights.shape == (6, len(p0), 2, 2)
    gt = p0[None] + offsets[:, None, :]
    err = np.linalg.norm(res.tracks - gt, axis=-1)[res.valid]
    assert res.valid[-1].mean() > 0.8
    assert np.median(err) < 0.2


def test_dense_flow_tracks_translation():
    frames, offsets = _translating_sequence()
    p0 = np.array([[80.0, 60.0], [60.0, 50.0], [100.0, 70.0]], np.float32)
    res = baselines.dense_flow_track(frames, p0)
    gt = p0[None] + offsets[:, None, :]
    assert np.median(np.linalg.norm(res.tracks - gt, axis=-1)) < 0.5


def test_klt_bad_input():
    frames, _ = _translating_sequence(T=2)
    with pytest.raises(ValueError, match="points0"):
        baselines.klt_track(frames, np.array([[1000.0, 5.0]]))
    with pytest.raises(ValueError, match="uint8"):
        baselines.klt_track(frames.astype(np.float32), np.array([[10.0, 5.0]]))


def test_klt_front_end_keeps_ids_tracks_motion_and_refills():
    """Online KLT with VINS-Mono's refill: a surviving id moves with the content (oracle: the known
    translation), lost features (content leaving the image) are replaced by new ids, every frame
    is refilled towards capacity, and newborns keep ``min_distance`` from the survivors."""
    T, shift = 12, (4.0, -1.5)
    frames, offsets = _translating_sequence(T=T, shift=shift)
    fe = baselines.KltFrontEnd(capacity=30, min_distance=10)
    state, out = fe.init(frames[0])
    assert out.valid.sum() > 10 and out.new[out.valid].all() and np.all(out.ids[~out.valid] == -1)
    first = {int(i): p for i, p in zip(out.ids[out.valid], out.positions[out.valid])}
    born_later = 0
    for j in range(1, T):
        state, out = fe.step(state, frames[j])
        live = out.valid
        assert out.valid.sum() <= 30 and len(set(out.ids[live])) == live.sum()
        np.testing.assert_array_equal(out.weights[live], np.broadcast_to(np.eye(2), (live.sum(), 2, 2)))
        old, new = live & ~out.new, live & out.new
        err = [
            np.abs(p - first[int(i)] - offsets[j]).max()
            for i, p in zip(out.ids[old], out.positions[old])
            if int(i) in first
        ]
        # LK's own accuracy on this texture at 4 px/frame: median ~0.03 px, worst ~0.46 px (a wrong
        # id or a feature left behind would be off by the whole motion, >= 4 px).
        assert err and np.median(err) < 0.1 and max(err) < 0.6, (j, sorted(err)[-3:])
        if new.any() and old.any():
            d = np.linalg.norm(out.positions[new][:, None] - out.positions[old][None], axis=-1)
            assert d.min() >= 10 - 1
        born_later += int(new.sum())
    assert born_later > 0, "content left the image, yet nothing was redetected"
    assert int(out.ids[out.valid].max()) >= len(first), "new features must get new ids"


def test_klt_lk_tracks_translation_and_follows_the_shipped_readout():
    """KLT + the shipped LK readout on an exactly translating photograph: sub-pixel tracks (the
    translation is the oracle), at least as close as KLT alone, and the readout moves KLT's
    positions (the polish is applied, not skipped)."""
    frames, offsets = _translating_sequence(T=8)
    p0 = cv2.goodFeaturesToTrack(frames[0], 40, 0.01, 8).reshape(-1, 2)
    p0 = p0[(p0[:, 0] > 20) & (p0[:, 0] < 140) & (p0[:, 1] > 20) & (p0[:, 1] < 100)]
    ours, klt = baselines.klt_lk_track(frames, p0), baselines.klt_track(frames, p0)
    gt = p0[None] + offsets[:, None, :]
    both = ours.valid & klt.valid
    assert ours.valid[-1].mean() > 0.8
    e_ours = np.linalg.norm(ours.tracks - gt, axis=-1)[both]
    e_klt = np.linalg.norm(klt.tracks - gt, axis=-1)[both]
    assert np.median(e_ours) < 0.1, np.median(e_ours)
    assert np.median(e_ours) <= np.median(e_klt) + 0.01
    assert np.abs(ours.tracks[1:][both[1:]] - klt.tracks[1:][both[1:]]).max() > 1e-3
    np.testing.assert_array_equal(ours.weights, np.broadcast_to(np.eye(2), ours.weights.shape))
