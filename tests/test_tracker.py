"""The KLTNet tracker's behaviour (offline and online) with randomly initialised networks: what is
checked here does not depend on trained weights (ids, lifetimes, compilation, shapes, errors)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import data_gen as dg
from kltnet_jax._compile_cache import compile_counts
from kltnet_jax.models import CoarseFlowConfig, RefinerConfig, init_coarse_flow, init_refiner
from kltnet_jax.pretrained import FlowPredictor
from kltnet_jax.tracker import Tracker, TrackerConfig

# One xdist worker for the whole module: the module's sequences and tracker are built once, on one worker.
pytestmark = pytest.mark.xdist_group("tracker_sequences")


@pytest.fixture(scope="module")
def sequence():
    cfg = dg.preset("debug", frames=8).sequence
    return dg.generate_sequence(cfg, seed=3)


def _random_tracker(median_scale: float = 1.0, **config) -> Tracker:
    fm, fp = init_coarse_flow(jax.random.key(0), CoarseFlowConfig(), (64, 64))
    # Non-zero heads: a zero-initialised offset head would make refinement invisible.
    rm, rp = init_refiner(jax.random.key(1), RefinerConfig())
    rp = jax.tree.map(lambda a: a + 0.05 * jax.random.normal(jax.random.key(2), a.shape, a.dtype), rp)
    cfg = TrackerConfig(**{"capacity": 24, "min_distance": 10, **config})
    return Tracker(FlowPredictor(fm, fp), rm, rp, median_scale=median_scale, config=cfg)


@pytest.fixture(scope="module")
def tracker():
    return _random_tracker()


@pytest.fixture(scope="module")
def long_sequence():
    cfg = dg.preset("debug", frames=48).sequence
    return dg.generate_sequence(cfg, seed=4)


def _compiled() -> int:
    # XLA compilations so far (the suite runs with the persistent cache off: every one is real).
    return compile_counts()["compiled"]


_compiled()  # start counting at import


def test_offline_track_compiles_once_for_every_length(long_sequence):
    tracker = _random_tracker()
    p0 = np.array([[40.0, 40.0], [80.0, 60.0], [120.0, 80.0]], np.float32)
    tracker.track(long_sequence.frames[:5], p0)
    before = _compiled()
    for T in (17, 48):
        res = tracker.track(long_sequence.frames[:T], p0)
        assert res.tracks.shape == (T, 3, 2)
    assert _compiled() == before, f"{_compiled() - before} compilations for new sequence lengths"
    assert tracker._step._cache_size() == 1
    # A few more points fill the same 32-slot bucket: still no compilation.
    tracker.track(long_sequence.frames[:5], np.concatenate([p0, p0 + 3.0]))
    assert _compiled() == before


@pytest.mark.parametrize("capacity, coarse_lk, atol", [(32, False, 0.0), (32, True, 0.0), (24, False, 1e-4)])
def test_online_without_redetection_equals_offline(long_sequence, capacity, coarse_lk, atol):
    """One recurrence: ``init``/``step`` with redetection off give ``track``'s tracks.  With as many
    slots online as ``track`` pads to (32), the two run the same compiled step on the same inputs:
    equal to the bit.  With 24 slots online XLA vectorises the step differently, and the float32
    rounding differs (1e-5 px here without the half-resolution LK level; with it, its Gauss-Newton
    steps amplify the rounding over 48 frames to 6e-3 .. 6e-2 px depending on the CPU, so that
    case is not compared)."""
    frames = long_sequence.frames
    # Random networks move little, so no patch leaves the image: set the median scale so that
    # the min-scale test drops tracks at various frames (trace W = s / median for anisotropic W).
    probe = _random_tracker(coarse_lk=coarse_lk).track(
        frames, np.array([[40.0, 40.0], [80.0, 60.0], [100.0, 50.0]], np.float32)
    )
    s = np.trace(probe.weights[1:], axis1=-2, axis2=-1)
    tracker = _random_tracker(
        median_scale=float(np.quantile(s, 0.02)) / TrackerConfig().min_scale,
        redetect=False,
        coarse_lk=coarse_lk,
        capacity=capacity,
    )
    state, out = tracker.init(frames[0])
    ids = out.ids[out.valid]
    assert len(ids) > 5
    online_pos, online_valid = [out.positions[out.valid]], [out.valid[out.valid]]
    online_W = [out.weights[out.valid]]
    slots = np.flatnonzero(out.valid)
    for f in frames[1:]:
        state, out = tracker.step(state, f)
        assert not out.new.any()
        online_pos.append(out.positions[slots])
        online_valid.append(out.valid[slots])
        online_W.append(out.weights[slots])
    res = tracker.track(frames, online_pos[0])
    np.testing.assert_array_equal(np.stack(online_valid), res.valid)
    assert res.valid[-1].any() and not res.valid[-1].all()  # some tracks are lost on the way: validity is tested
    v = res.valid
    np.testing.assert_allclose(np.stack(online_pos)[v], res.tracks[v], atol=atol)
    # W follows the positions: its entries (~1e-3 .. 1) then differ by up to 2e-5.
    np.testing.assert_allclose(np.stack(online_W)[v], res.weights[v], rtol=1e-4 if atol else 0.0, atol=min(atol, 1e-6))
    # Refinement is visible: the refined positions are not the coarse flow's alone (non-zero heads).
    assert np.abs(res.tracks[1] - res.tracks[0]).max() > 0


def test_min_scale_drops_observations(sequence):
    p0 = np.array([[40.0, 40.0], [80.0, 60.0], [120.0, 80.0]], np.float32)
    frames = sequence.frames
    tracker = _random_tracker(median_scale=1e-6)
    kept = tracker.track(frames, p0)
    assert kept.valid[1:].all()
    # The median scale is an argument of the compiled step, not a constant in it: a new value
    # takes effect at once and compiles nothing, and a tracker built with it runs the same program.
    tracker.median_scale = 1e9
    dropped = tracker.track(frames, p0)
    assert not dropped.valid[1:].any()
    assert tracker._step._cache_size() == 1
    other = _random_tracker(median_scale=1e9)
    args = lambda tr: (
        tr._fparams,
        tr.refiner_params,
        tr._empty_state(frames[0], 32).device_arrays,  # noqa: E731
        jax.device_put(frames[1]),
        tr._scales,
    )
    assert other._step.lower(*args(other)).as_text() == tracker._step.lower(*args(tracker)).as_text()
    # The weights are divided by the median scale.
    np.testing.assert_allclose(kept.weights[1] * 1e-6, dropped.weights[1] * 1e9, rtol=1e-4)


def test_redetection_respects_min_distance(long_sequence):
    tracker = _random_tracker(capacity=40, min_distance=12)
    frames = long_sequence.frames
    state, out = tracker.init(frames[0])
    born = 0
    for k, f in enumerate(frames[1:12]):
        if k % 3 == 1:
            # Free every third slot, so each refill has room: with features kept to 1 px of the
            # border, few tracks of this short sequence are lost on their own.
            alive = np.asarray(state.alive).copy()
            alive[::3] = False
            state = state._replace(alive=jnp.asarray(alive))
        state, out = tracker.step(state, f)
        old = out.valid & ~out.new
        for p in out.positions[out.new]:
            d = np.linalg.norm(out.positions[old] - p, axis=1)
            assert d.size == 0 or d.min() >= 12 - 1, d.min()
        born += out.new.sum()
        # New detections start at their GFTT position with W = I.
        np.testing.assert_array_equal(out.weights[out.new], np.broadcast_to(np.eye(2), (out.new.sum(), 2, 2)))
    assert born > 0, "nothing was redetected: the test would not see the mask"


def test_offline_track_shapes_and_validity(tracker, sequence):
    frames = sequence.frames
    p0 = np.array([[40.0, 40.0], [80.0, 60.0], [120.0, 80.0], [0.3, 0.3]], np.float32)
    res = tracker.track(frames, p0)
    T = len(frames)
    assert res.tracks.shape == (T, 4, 2) and res.valid.shape == (T, 4) and res.weights.shape == (T, 4, 2, 2)
    np.testing.assert_array_equal(res.tracks[0], p0)
    # A feature less than 1 px inside the image (VINS-Mono's inBorder) is lost at once and stays lost.
    assert not res.valid[1:, 3].any()
    assert res.valid[1:, 0].all()
    # Lost tracks never come back.
    for p in range(4):
        v = res.valid[:, p]
        assert np.all(v[np.argmin(v) :] == False) or v.all()  # noqa: E712


def test_online_ids_stable_and_single_compile(tracker, sequence):
    frames = sequence.frames
    state, out = tracker.init(frames[0])
    assert out.valid.sum() > 0
    assert len(set(out.ids[out.valid])) == out.valid.sum()
    seen_dead: set[int] = set()
    id_slot = {int(i): s for s, i in enumerate(out.ids) if i >= 0}
    cache0 = None
    for j in range(1, len(frames)):
        prev_ids = {int(i) for i in out.ids[out.valid]}
        state, out = tracker.step(state, frames[j])
        ids = out.ids[out.valid]
        assert len(set(ids.tolist())) == len(ids), "duplicate ids"
        alive_now = {int(i) for i in ids}
        # A track keeps its slot for life; new ones get fresh ids never used before.
        for s, i in enumerate(out.ids):
            if i < 0:
                continue
            if out.new[s]:
                assert i not in id_slot and i not in seen_dead
                id_slot[int(i)] = s
            else:
                assert id_slot[int(i)] == s
        seen_dead |= prev_ids - alive_now
        assert not (seen_dead & alive_now), "a dropped track came back"
        if j == 1:
            cache0 = tracker._step._cache_size()
    assert tracker._step._cache_size() == cache0, "the per-frame step recompiled"


def test_bad_input(tracker, sequence):
    frames = sequence.frames
    with pytest.raises(ValueError, match="uint8"):
        tracker.track(frames.astype(np.float32), np.zeros((1, 2), np.float32) + 40)
    with pytest.raises(ValueError, match="inside"):
        tracker.track(frames, np.array([[1e4, 3.0]], np.float32))
    with pytest.raises(ValueError, match=r"\(P, 2\)"):
        tracker.track(frames, np.zeros((3,), np.float32))
    state, _ = tracker.init(frames[0])
    with pytest.raises(ValueError, match="differs"):
        tracker.step(state, frames[1][:-16])


def test_online_step_has_no_hidden_transfers(tracker, sequence):
    """Inside ``step`` the only host<->device copies are the explicit ones (frame in, per-slot
    outputs out, new detections in): an implicit one (NumPy parameters or host arrays handed to
    a compiled function, ``np.asarray`` of a device array, a Python scalar argument) raises."""
    frames = sequence.frames
    state, _ = tracker.init(frames[0])
    state, _ = tracker.step(state, frames[1])  # compile outside the guard
    with jax.transfer_guard("disallow"):
        for f in frames[2:]:
            state, out = tracker.step(state, f)
    assert out.valid.any()
    # The guard is live: an implicit transfer in the same setting does raise.
    with pytest.raises(Exception, match="[Dd]isallowed"):
        with jax.transfer_guard("disallow"):
            tracker._step(
                tracker._fparams,
                tracker.refiner_params,
                tuple(np.asarray(a) for a in state.device_arrays),
                jax.device_put(frames[1]),
                tracker._scales,
            )


def test_from_files_warns_when_the_refiner_names_other_flow_weights(tmp_path):
    import dataclasses
    import warnings

    from kltnet_jax.pretrained import read_weights
    from kltnet_jax.train import save_params

    fm, fp = init_coarse_flow(jax.random.key(0), CoarseFlowConfig(), (64, 64))
    rm, rp = init_refiner(jax.random.key(1), RefinerConfig())
    flow_path = tmp_path / "flow.msgpack"
    save_params(flow_path, fp, {"model_config": dataclasses.asdict(fm.config)})
    sha = read_weights(flow_path)[1]["sha256"]
    for name, recorded in (("same", sha), ("other", "0" * 64), ("unknown", None)):
        path = tmp_path / f"refiner_{name}.msgpack"
        save_params(path, rp, {"model_config": dataclasses.asdict(rm.config), "flow_weights_sha256": recorded})
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            Tracker.from_files(flow_path, path)
        hits = [w for w in caught if "trained on coarse-flow weights" in str(w.message)]
        assert len(hits) == (name == "other"), name


def test_coarse_only_tracker_chains_the_coarse_flow(sequence):
    """``Tracker.coarse_only`` (R1) follows ``eval.baselines.coarse_track``'s independent loop:
    same positions while both keep a track, W = I."""
    from kltnet_jax.eval.baselines import coarse_track

    fm, fp = init_coarse_flow(jax.random.key(0), CoarseFlowConfig(), (64, 64))
    fp = jax.tree.map(lambda a: a + 0.05 * jax.random.normal(jax.random.key(5), a.shape, a.dtype), fp)
    flow = FlowPredictor(fm, fp)
    from kltnet_jax.models import CoarseOnlyRefiner

    tr = Tracker(flow, CoarseOnlyRefiner(), {}, 1.0, TrackerConfig(capacity=24, min_distance=10, coarse_lk=False))
    frames = sequence.frames
    H, W = frames.shape[1:3]
    pts = (
        np.stack(np.meshgrid(np.linspace(30, W - 31, 4), np.linspace(30, H - 31, 3)), -1)
        .reshape(-1, 2)
        .astype(np.float32)
    )
    ours, ref = tr.track(frames, pts), coarse_track(flow, frames, pts)
    both = ours.valid & ref.valid
    assert both[1:].sum() >= 0.5 * both[1:].size
    moved = np.abs(ref.tracks[-1] - pts).max()
    assert moved > 0.1  # the perturbed flow net does move points, so equality is not trivial
    np.testing.assert_allclose(ours.tracks[both], ref.tracks[both], atol=1e-3)
    np.testing.assert_array_equal(ours.weights[ours.valid], np.broadcast_to(np.eye(2), (int(ours.valid.sum()), 2, 2)))


def test_a_refiner_with_flowdec_zeroed_tracks_as_coarse_lk(sequence):
    """``Tracker.pretrained("coarse_lk")`` is the shipped tracker without its learned offset: the
    shipped refiner with FlowDec's output layer zeroed follows the same positions (its learned W
    differs, so only the positions and the validity are compared while the scale test passes)."""
    from kltnet_jax.pretrained import load_refiner, pretrained_refiner

    coarse = Tracker.pretrained("coarse_lk", TrackerConfig(capacity=24, min_distance=10))
    path, overrides = pretrained_refiner("refiner")
    model, params, meta = load_refiner(path, overrides)
    zeroed = jax.tree_util.tree_map_with_path(
        lambda p, a: jnp.zeros_like(a) if "FlowDec_out" in jax.tree_util.keystr(p) else a, params
    )
    assert any("FlowDec_out" in jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path(params)[0])
    learned = Tracker(coarse.flow, model, zeroed, 1e-6, TrackerConfig(capacity=24, min_distance=10))
    frames = sequence.frames
    H, W = frames.shape[1:3]
    pts = np.stack(np.meshgrid(np.linspace(20, W - 21, 4), np.linspace(20, H - 21, 3)), -1).reshape(-1, 2)
    a, b = coarse.track(frames, pts.astype(np.float32)), learned.track(frames, pts.astype(np.float32))
    np.testing.assert_array_equal(a.valid, b.valid)
    assert a.valid[1:].sum() >= 0.5 * a.valid[1:].size
    np.testing.assert_allclose(a.tracks[a.valid], b.tracks[a.valid], atol=1e-4)
    # The readout does move points off the coarse flow: with no LK the tracks differ.
    plain = Tracker(coarse.flow, type(coarse.refiner)(), {}, 1.0, TrackerConfig(capacity=24, min_distance=10))
    c = plain.track(frames, pts.astype(np.float32))
    both = a.valid & c.valid
    assert np.abs(a.tracks[both] - c.tracks[both]).max() > 0.05
    np.testing.assert_array_equal(a.weights[a.valid], np.broadcast_to(np.eye(2), (int(a.valid.sum()), 2, 2)))
