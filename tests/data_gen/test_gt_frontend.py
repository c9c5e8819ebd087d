"""The ground-truth front end: exact projections of scene points (oracle: data_gen's own
``track_points`` from the same pixels), stable ids, VINS-style refill, drops when out of view."""

from __future__ import annotations

import numpy as np
import pytest

import data_gen as dg


@pytest.fixture(scope="module")
def seq():
    return dg.generate_sequence(dg.preset("debug", frames=8).sequence, 3)


def test_positions_are_projections_ids_stable_and_refill(seq):
    cfg = dg.TrackConfig(min_distance=8.0)
    fe = dg.GroundTruthFrontEnd(seq, capacity=40, cfg=cfg)
    state, out = fe.init(seq.frames[0])
    first = out.valid & out.new
    assert first.sum() > 5 and np.all(out.ids[~out.valid] == -1)
    oracle = dg.track_points(seq, out.positions[first].astype(np.float64), cfg)
    id_to_col = {int(i): c for c, i in enumerate(out.ids[first])}
    refilled = 0
    for j in range(1, len(seq)):
        state, out = fe.step(state, seq.frames[j])
        live = out.valid
        assert len(set(out.ids[live])) == live.sum() <= 40
        for i, p in zip(out.ids[live & ~out.new], out.positions[live & ~out.new]):
            if int(i) in id_to_col:
                c = id_to_col[int(i)]
                assert oracle.visible[j, c], "a track the visibility test drops must not be reported"
                np.testing.assert_allclose(p, oracle.tracks[j, c], atol=1e-3)
        # Frame-0 points the visibility test drops are gone from the output.
        gone = [i for i, c in id_to_col.items() if not oracle.visible[: j + 1, c].all()]
        assert not set(gone) & set(out.ids[live].tolist())
        new, old = live & out.new, live & ~out.new
        if new.any() and old.any():
            d = np.linalg.norm(out.positions[new][:, None] - out.positions[old][None], axis=-1)
            assert d.min() >= cfg.min_distance - 1e-6
        refilled += int(new.sum())
    assert refilled > 0
    with pytest.raises(ValueError, match="frames"):
        fe.step(state, None)


def test_noise_is_added_and_seeded(seq):
    cfg = dg.TrackConfig(min_distance=5.0)
    a = dg.GroundTruthFrontEnd(seq, capacity=100, cfg=cfg, noise_px=0.5, seed=1).init()[1]
    b = dg.GroundTruthFrontEnd(seq, capacity=100, cfg=cfg, noise_px=0.5, seed=1).init()[1]
    c = dg.GroundTruthFrontEnd(seq, capacity=100, cfg=cfg).init()[1]
    np.testing.assert_array_equal(a.positions, b.positions)
    d = (a.positions - c.positions)[a.valid]
    assert d.size >= 100 and 0.4 < d.std() < 0.6, (d.size, d.std())
