"""``data_gen.flow_pairs`` / ``select_pairs`` / ``motorcycle_pair``: the pairs the flow evaluation reads."""

import types

import numpy as np
import pytest
import skimage.data

import data_gen
from data_gen.presets import preset


@pytest.fixture(scope="module")
def two_sequences(tmp_path_factory):
    """2 sequences x 3 frames: pairs 0, 1 in sequence 0 and 2, 3 in sequence 1."""
    root = tmp_path_factory.mktemp("flow_pairs_data")
    data_gen.write_dataset(root, preset("debug", sequences=2, frames=3), "debug")
    return root


def test_flow_pairs_yields_consecutive_frames_with_their_gt_flow(two_sequences):
    ds = data_gen.Dataset(two_sequences)
    pairs = data_gen.flow_pairs(ds)
    assert isinstance(pairs, types.GeneratorType)  # lazy: one pair decoded at a time
    pairs = list(pairs)
    assert len(pairs) == ds.num_flow_pairs == 4
    track_cfg = data_gen.TrackConfig(**ds.manifest["config"]["tracks"])
    expected = [(0, 0), (0, 1), (1, 0), (1, 1)]  # (sequence, first frame) of pair k
    for pair, (s, i) in zip(pairs, expected):
        seq = ds.sequence(s)
        np.testing.assert_array_equal(pair.frame0, seq.frames[i])
        np.testing.assert_array_equal(pair.frame1, seq.frames[i + 1])
        flow, valid = data_gen.sequence_flow(seq, i, track_cfg)
        np.testing.assert_array_equal(pair.valid, valid)
        np.testing.assert_allclose(pair.flow, flow, atol=1e-6)
        assert pair.valid.mean() > 0.5
    # The two pairs of a sequence are different motions, not one pair repeated.
    assert not np.array_equal(pairs[0].frame0, pairs[1].frame0)


def test_flow_pairs_takes_a_path_and_the_given_indices_in_order(two_sequences):
    ds = data_gen.Dataset(two_sequences)
    got = list(data_gen.flow_pairs(two_sequences, [3, 0]))
    assert len(got) == 2
    np.testing.assert_array_equal(got[0].frame0, ds.sequence(1).frames[1])
    np.testing.assert_array_equal(got[1].frame1, ds.sequence(0).frames[1])
    assert list(data_gen.flow_pairs(ds, [])) == []


def test_select_pairs():
    assert data_gen.select_pairs(10, 3) == [0, 3, 6]  # stride 10 // 3 = 3
    assert data_gen.select_pairs(10, 3, 4) == [0, 4, 8]
    assert data_gen.select_pairs(10, 2, 1) == [0, 1]  # at most max_pairs
    assert data_gen.select_pairs(5, 60) == [0, 1, 2, 3, 4]  # fewer pairs than asked for
    assert data_gen.select_pairs(0, 5) == [] and data_gen.select_pairs(5, 0) == []
    with pytest.raises(ValueError, match="pair_stride"):
        data_gen.select_pairs(10, 3, 0)


def test_motorcycle_pair_is_left_to_right_with_negated_disparity():
    left, right, disp = skimage.data.stereo_motorcycle()  # 500 x 741
    p = data_gen.motorcycle_pair()
    assert p.frame0.shape == p.frame1.shape == (496, 736, 3) and p.frame0.dtype == np.uint8
    np.testing.assert_array_equal(p.frame0, left[:496, :736])
    np.testing.assert_array_equal(p.frame1, right[:496, :736])
    d = disp[:496, :736]
    np.testing.assert_array_equal(p.valid, np.isfinite(d))
    np.testing.assert_array_equal(p.flow[..., 0][p.valid], -d[p.valid])
    assert np.all(p.flow[..., 1] == 0) and np.all(p.flow[~p.valid] == 0)
    assert data_gen.motorcycle_pair(100).valid.shape == (500, 700)
