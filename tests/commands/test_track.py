"""`kltnet track` on a folder of images written by the test (random-weight tracker injected so the
test does not depend on training; the shipped weights are exercised by the demo test)."""

from __future__ import annotations

import csv
import json

import cv2
import jax
import numpy as np
import pytest

import data_gen as dg
from kltnet_jax.commands.track import TrackArgs, iter_frames, run_track
from kltnet_jax.models import CoarseFlowConfig, RefinerConfig, init_coarse_flow, init_refiner
from kltnet_jax.pretrained import FlowPredictor
from kltnet_jax.tracker import Tracker, TrackerConfig
from kltnet_jax.viz import logged_entities

# One xdist worker for the whole module: the shipped tracker is built and compiled once, on one worker.
pytestmark = pytest.mark.xdist_group("track_cmd_tracker")


@pytest.fixture(scope="module")
def tracker():
    fm, fp = init_coarse_flow(jax.random.key(0), CoarseFlowConfig(), (64, 64))
    rm, rp = init_refiner(jax.random.key(1), RefinerConfig())
    return Tracker(FlowPredictor(fm, fp), rm, rp, 1.0, TrackerConfig(capacity=20, min_distance=10))


@pytest.fixture(scope="module")
def image_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("frames")
    seq = dg.generate_sequence(dg.preset("debug", frames=5).sequence, seed=11)
    for j, f in enumerate(seq.frames):
        cv2.imwrite(str(d / f"{1000 + j}.png"), cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    return d, seq.frames


def test_track_folder_csv_matches_tracker(tracker, image_dir, tmp_path):
    d, frames = image_dir
    out = tmp_path / "out"
    path = run_track(TrackArgs(input=d, out=out, recording=True), tracker=tracker)
    rows = list(csv.DictReader(open(path)))
    assert rows and set(rows[0]) == {"frame", "timestamp", "track_id", "u", "v", "w_xx", "w_xy", "w_yy", "valid"}
    assert rows[0]["timestamp"] == "1000"
    # The same tracker run by hand gives the same features.
    state, o = tracker.init(frames[0])
    expect = [o]
    for f in frames[1:]:
        state, o = tracker.step(state, f)
        expect.append(o)
    for j, o in enumerate(expect):
        mine = {int(r["track_id"]): (float(r["u"]), float(r["v"])) for r in rows if int(r["frame"]) == j}
        assert set(mine) == set(o.ids[o.valid].tolist())
        for s in np.flatnonzero(o.valid):
            np.testing.assert_allclose(mine[int(o.ids[s])], o.positions[s], atol=1e-3)
    lines = [json.loads(l) for l in open(out / "features.jsonl")]
    assert len(lines) == len(frames)
    ents = logged_entities(out / "tracks.rrd")
    assert any(e.endswith("image/rgb") for e in ents) and any(e.endswith("image/tracks") for e in ents)


def test_track_input_errors(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match="no images"):
        list(iter_frames(empty))
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    cv2.imwrite(str(mixed / "a.png"), np.zeros((32, 48, 3), np.uint8))
    cv2.imwrite(str(mixed / "b.png"), np.zeros((40, 48, 3), np.uint8))
    with pytest.raises(ValueError, match="one size"):
        list(iter_frames(mixed))
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "x.png").write_bytes(b"not a png")
    with pytest.raises(ValueError, match="cannot read"):
        list(iter_frames(bad))
    with pytest.raises(FileNotFoundError):
        list(iter_frames(tmp_path / "missing"))
    (tmp_path / "v.mp4").write_bytes(b"junk")
    with pytest.raises(ValueError, match="video"):
        list(iter_frames(tmp_path / "v.mp4"))


def test_real_image_folders_as_they_come(tmp_path):
    """8- and 16-bit, grey and colour (with or without alpha) files read as the same 8-bit image;
    a float image is refused in one line naming the file."""
    import cv2

    from kltnet_jax.commands.track import iter_frames
    from kltnet_jax.io import read_image

    rng = np.random.default_rng(0)
    grey8 = rng.integers(0, 256, (24, 32), dtype=np.uint8)
    files = {
        "g8.png": grey8,
        "g16.png": grey8.astype(np.uint16) * 257,
        "c8.png": np.repeat(grey8[..., None], 3, -1),
        "c16a.png": np.concatenate(
            [np.repeat(grey8[..., None], 3, -1).astype(np.uint16) * 257, np.full((24, 32, 1), 65535, np.uint16)], -1
        ),
    }
    for name, img in files.items():
        assert cv2.imwrite(str(tmp_path / name), img)
    for name in files:
        img = read_image(tmp_path / name)
        assert img.dtype == np.uint8
        np.testing.assert_array_equal(img if img.ndim == 2 else img[..., 0], grey8, err_msg=name)
    frames = [f for f, _ in iter_frames(tmp_path)]
    assert len(frames) == 4 and all(f.shape == (24, 32, 3) and f.dtype == np.uint8 for f in frames)
    bad = tmp_path / "bad"
    bad.mkdir()
    assert cv2.imwrite(str(bad / "f.tiff"), rng.random((24, 32)).astype(np.float32))
    with pytest.raises(ValueError, match=r"f\.tiff: float32 pixels are not supported"):
        list(iter_frames(bad))
