"""The KLTNet recurrence (lax.scan, p_{j-1} detached) against an explicit Python loop."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kltnet_jax.models import RefinerConfig, init_refiner, refine_sequence, sparse_flow
from kltnet_jax.ops import extract_patches


def _inputs(rng, N=5, H=64, W=80, P=6):
    frames = jnp.asarray(rng.uniform(size=(N, H, W)).astype(np.float32))
    flows = jnp.asarray(rng.normal(scale=0.4, size=(N - 1, H // 4, W // 4, 2)).astype(np.float32))
    p0 = jnp.asarray(rng.uniform([20, 20], [W - 21, H - 21], size=(P, 2)).astype(np.float32))
    return frames, flows, p0


@pytest.fixture(scope="module")
def refiner():
    model, params = init_refiner(jax.random.key(3), RefinerConfig())
    # Perturb the zero-initialised heads so offsets are non-trivial and depend on the inputs.
    leaves, tree = jax.tree.flatten(params)
    ks = jax.random.split(jax.random.key(4), len(leaves))
    leaves = [l + 0.05 * jax.random.normal(k, l.shape) for l, k in zip(leaves, ks)]
    return model, jax.tree.unflatten(tree, leaves)


def _loop(refine, frames, flows, p0):
    x0, _ = extract_patches(frames[0], p0)
    p_prev, p_pp = p0, p0
    out = []
    for j in range(1, frames.shape[0]):
        fc = sparse_flow(flows[j - 1], p_prev)
        pc = p_prev + fc
        xp, _ = extract_patches(frames[j - 1], p_prev)
        xc, _ = extract_patches(frames[j], pc)
        o = refine(x0, xp, xc, fc, p_prev - p_pp)
        p = pc + o.offset
        out.append(p)
        p_pp, p_prev = p_prev, p
    return jnp.stack(out)


def test_scan_matches_python_loop(rng, refiner):
    model, params = refiner
    frames, flows, p0 = _inputs(rng)
    refine = lambda *a: model.apply(params, *a)  # noqa: E731
    u = refine_sequence(refine, frames, flows, p0)
    ref = _loop(refine, frames, flows, p0)
    np.testing.assert_allclose(u.positions, ref, atol=1e-4)
    assert not np.allclose(u.offset, 0)
    np.testing.assert_allclose(u.positions, u.coarse + u.offset, atol=1e-5)


def test_positions_are_detached_between_frames(rng, refiner):
    """Every p_coarse_j is built from a detached p_{j-1}: no gradient flows back along the chain."""
    model, params = refiner
    frames, flows, p0 = _inputs(rng)

    def first_pos(p):
        return refine_sequence(lambda *a: model.apply(params, *a), frames, flows, p).coarse[-1].sum()

    np.testing.assert_allclose(jax.grad(first_pos)(p0), 0.0, atol=1e-7)


def test_bad_shapes(rng, refiner):
    model, params = refiner
    frames, flows, p0 = _inputs(rng)
    with pytest.raises(ValueError, match="N-1"):
        refine_sequence(lambda *a: model.apply(params, *a), frames, flows[:-1], p0)


def test_reference_hook_gives_the_same_recurrence_and_gradients(rng, refiner):
    """``refine_sequences(reference=...)`` (X0's features once per track) gives the same positions,
    weights and parameter gradients as the refiner recomputing them at every frame."""
    from kltnet_jax.models import reference_patch, refine_sequences

    model, params = refiner
    frames, flows, p0 = _inputs(rng)

    def run(p, hoist):
        u = refine_sequences(
            lambda *a: model.apply(p, *a),
            frames[None],
            flows[None],
            p0[None],
            reference=(lambda x0: reference_patch(model, p, x0)) if hoist else None,
        )
        return jnp.sum(u.positions) + jnp.sum(u.W), u

    (la, ua), ga = jax.jit(jax.value_and_grad(lambda p: run(p, False), has_aux=True))(params)
    (lb, ub), gb = jax.jit(jax.value_and_grad(lambda p: run(p, True), has_aux=True))(params)
    # float32 rounding fed back through 4 frames (positions choose where the next patches are
    # sampled) with this random refiner's large offsets: ~1e-5 relative.
    np.testing.assert_allclose(ub.positions, ua.positions, rtol=3e-5, atol=1e-5)
    np.testing.assert_allclose(ub.W, ua.W, rtol=1e-4, atol=1e-5)
    np.testing.assert_array_equal(ub.patch_valid, ua.patch_valid)
    for a, b in zip(jax.tree.leaves(ga), jax.tree.leaves(gb)):
        np.testing.assert_allclose(b, a, rtol=1e-3, atol=1e-5 * float(jnp.abs(a).max()) + 1e-9)


def test_half_resolution_lk_reaches_twice_as_far_and_leaves_small_errors_alone():
    """A photograph moved by (5.6, -4.3) px with the coarse position left at the old one (7.1 px
    off, beyond the full-resolution readout's +-5 px): the half-resolution level brings most
    corners within 1 px; a coarse position already within 2 px of the truth is left as it is."""
    import cv2
    import skimage.data

    from kltnet_jax.models import half_resolution_lk

    big = skimage.data.camera().astype(np.float32) / 255.0
    shift = np.array([5.6, -4.3])
    H, W = 200, 240
    c = np.array([150.0 + (W - 1) / 2, 160.0 + (H - 1) / 2])
    f0 = cv2.getRectSubPix(big, (W, H), tuple(c))
    f1 = cv2.getRectSubPix(big, (W, H), tuple(c - shift))
    g = cv2.goodFeaturesToTrack((f0 * 255).astype(np.uint8), 40, 0.05, 10)
    p = g.reshape(-1, 2).astype(np.float32)
    p = p[np.all((p > 30) & (p < np.array([W - 31, H - 31])), axis=1)][None]
    imgs = jnp.asarray(f0)[None], jnp.asarray(f1)[None]
    moved = np.asarray(half_resolution_lk(*imgs, jnp.asarray(p), jnp.asarray(p)))
    err = np.linalg.norm(moved[0] - (p[0] + shift), axis=1)
    assert p.shape[1] >= 10 and np.median(err) < 0.5 and np.mean(err < 1.0) > 0.8, err
    near = p + shift + 1.2
    kept = np.asarray(half_resolution_lk(*imgs, jnp.asarray(p), jnp.asarray(near, jnp.float32)))
    np.testing.assert_array_equal(kept, near.astype(np.float32))
