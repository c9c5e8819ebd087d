"""Mixture-of-Laplace loss against a direct float64 formula; masks; extremes; empty mask; EPE."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kltnet_jax.losses import epe, match_loss, mol_loss


def _direct_mol(flows, mols, gt, valid, gamma, max_flow):
    """numpy float64: per axis nll = -log(pi0 e^{-e} + pi1 e^{-e/b1} / b1) (the 1/2 of the Laplace
    density dropped), b1 = exp(clip(c, 0, 10)), pi = softmax(a0, a1); mean over masked pixels and
    both axes; iteration i weighted gamma^(n-i-1)."""
    flows, mols, gt = (np.asarray(a, np.float64) for a in (flows, mols, gt))
    mask = np.asarray(valid) & (np.linalg.norm(gt, axis=-1) < max_flow)
    n = flows.shape[0]
    total = 0.0
    for i in range(n):
        a = mols[i, ..., :2]
        pi = np.exp(a - a.max(-1, keepdims=True))
        pi /= pi.sum(-1, keepdims=True)
        b1 = np.exp(np.clip(mols[i, ..., 2], 0, 10))[..., None]
        e = np.abs(gt - flows[i])
        lik = pi[..., 0:1] * np.exp(-e) + pi[..., 1:2] * np.exp(-e / b1) / b1
        nll = -np.log(lik)
        total += gamma ** (n - i - 1) * nll[mask].sum() / (2 * mask.sum())
    return total


def _inputs(rng, n=3, shape=(2, 5, 6)):
    flows = rng.normal(scale=3, size=(n, *shape, 2))
    mols = rng.normal(scale=2, size=(n, *shape, 3))
    gt = rng.normal(scale=3, size=(*shape, 2))
    valid = rng.uniform(size=shape) > 0.3
    return flows, mols, gt, valid


def test_matches_direct_formula(x64, rng):
    flows, mols, gt, valid = _inputs(rng)
    gt[0, 0, 0] = (500.0, 0.0)  # beyond max_flow: masked
    mols[1, 0, 1, 2] = 15.0  # above the log-b clamp
    mols[1, 0, 2, 2] = -4.0  # below it
    args = (jnp.asarray(a) for a in (flows, mols, gt, valid))
    got = mol_loss(*args, gamma=0.85, max_flow=400.0)
    want = _direct_mol(flows, mols, gt, valid, 0.85, 400.0)
    np.testing.assert_allclose(float(got), want, rtol=1e-12)


def test_mask_honoured(rng):
    flows, mols, gt, valid = (jnp.asarray(a, jnp.float32) if a.dtype != bool else jnp.asarray(a) for a in _inputs(rng))
    base = mol_loss(flows, mols, gt, valid)
    # Changing anything at masked-out pixels (including NaN/inf ground truth) changes nothing.
    inv = ~valid
    gt2 = jnp.where(inv[..., None], jnp.nan, gt)
    gt2 = gt2.at[0, 0, 0].set(jnp.where(inv[0, 0, 0], jnp.inf, gt2[0, 0, 0]))
    flows2 = jnp.where(inv[None, ..., None], 1e6, flows)
    got = mol_loss(flows2, mols, gt2, valid)
    np.testing.assert_allclose(float(got), float(base), rtol=1e-6)
    # Pixels with |gt| >= max_flow are dropped as if invalid.
    big = gt.at[0, 1, 1].set(jnp.array([0.0, 450.0]))
    v2 = valid.at[0, 1, 1].set(False)
    got, want = mol_loss(flows, mols, big, valid), mol_loss(flows, mols, gt, v2)
    np.testing.assert_allclose(float(got), float(want), rtol=1e-6)
    g = jax.grad(lambda f: mol_loss(f, mols, gt2, valid))(flows2)
    assert np.all(np.isfinite(np.asarray(g)))
    assert np.all(np.asarray(g)[:, np.asarray(inv)] == 0)


def test_finite_under_extremes(rng):
    flows, mols, gt, valid = _inputs(rng)
    flows = flows * 1e6  # huge errors
    mols[..., :2] = rng.choice([-1e4, 1e4], size=mols[..., :2].shape)  # saturated mixture logits
    mols[..., 2] = rng.choice([-1e4, 1e4], size=mols[..., 2].shape)  # log b far outside the clamp
    args = [jnp.asarray(a, jnp.float32) for a in (flows, mols, gt)]
    val, grads = jax.value_and_grad(lambda f, m: mol_loss(f, m, args[2], jnp.asarray(valid)), argnums=(0, 1))(*args[:2])
    assert np.isfinite(float(val))
    assert all(np.all(np.isfinite(np.asarray(g))) for g in grads)


def test_empty_mask_zero_loss_and_grad(rng):
    flows, mols, gt, _ = _inputs(rng)
    flows, mols = jnp.asarray(flows, jnp.float32), jnp.asarray(mols, jnp.float32)
    gt = jnp.full(gt.shape, jnp.nan, jnp.float32)
    valid = jnp.zeros(gt.shape[:-1], bool)
    val, grads = jax.value_and_grad(lambda f, m: mol_loss(f, m, gt, valid), argnums=(0, 1))(flows, mols)
    assert float(val) == 0.0
    assert all(np.all(np.asarray(g) == 0) for g in grads)
    # All ground truth beyond max_flow is also an empty mask.
    far = jnp.full(gt.shape, 1e3, jnp.float32)
    assert float(mol_loss(flows, mols, far, None)) == 0.0


def test_loss_is_minimised_by_exact_sharp_prediction(rng):
    """nll >= 0 (log b >= 0, log pi <= 0, log 2 dropped), = 0 only for zero error with all weight on
    the b = 1 component: the loss has the right minimiser."""
    _, mols, gt, valid = _inputs(rng, n=1)
    flows = jnp.asarray(gt[None], jnp.float32)
    sharp = jnp.asarray(mols, jnp.float32).at[..., 0].set(50.0).at[..., 1].set(-50.0)
    assert abs(float(mol_loss(flows, sharp, jnp.asarray(gt, jnp.float32), jnp.asarray(valid)))) < 1e-6
    off = mol_loss(flows + 0.5, jnp.asarray(mols, jnp.float32), jnp.asarray(gt, jnp.float32), jnp.asarray(valid))
    assert float(off) > 0


def test_epe(x64, rng):
    _, _, gt, valid = _inputs(rng)
    pred = gt + rng.normal(size=gt.shape)
    pred[0, 0, 0] = gt[0, 0, 0]  # zero error at a valid pixel: gradient must stay finite
    valid[0, 0, 0] = True
    want = np.linalg.norm(pred - gt, axis=-1)[valid].mean()
    got = epe(jnp.asarray(pred), jnp.asarray(gt), jnp.asarray(valid))
    np.testing.assert_allclose(float(got), want, rtol=1e-12)
    g = jax.grad(lambda p: epe(p, jnp.asarray(gt), jnp.asarray(valid)))(jnp.asarray(pred))
    assert np.all(np.isfinite(np.asarray(g)))
    assert float(epe(jnp.asarray(pred), jnp.asarray(gt), jnp.zeros(valid.shape, bool))) == 0.0


# --- stage-2 losses -------------------------------------------------------------------------


def test_offset_l1_hand_computed():
    from kltnet_jax.losses import offset_l1

    off = jnp.array([[1.0, 2.0], [0.0, 0.0], [5.0, 5.0]])
    tgt = jnp.array([[0.5, 2.5], [1.0, -1.0], [jnp.nan, 0.0]])
    mask = jnp.array([True, True, False])
    # (0.5 + 0.5) and (1 + 1): mean 1.5; the NaN target is masked and must not leak.
    assert float(offset_l1(off, tgt, mask)) == pytest.approx(1.5)
    g = jax.grad(lambda o: offset_l1(o, tgt, mask))(off)
    assert np.all(np.isfinite(np.asarray(g))) and np.all(np.asarray(g)[2] == 0)


def test_gaussian_nll_matches_scipy(rng):
    from scipy.stats import multivariate_normal

    from kltnet_jax.geometry import weight_matrix
    from kltnet_jax.losses import gaussian_nll

    raw = rng.normal(size=(20, 3))
    W = np.asarray(weight_matrix(jnp.asarray(raw, jnp.float32)), np.float64)
    r = rng.normal(size=(20, 2))
    want = np.mean(
        [-multivariate_normal(np.zeros(2), np.linalg.inv(Wi)).logpdf(ri) - np.log(2 * np.pi) for Wi, ri in zip(W, r)]
    )
    got = gaussian_nll(jnp.asarray(r, jnp.float32), jnp.asarray(W, jnp.float32), jnp.ones(20, bool))
    assert float(got) == pytest.approx(want, rel=1e-4, abs=1e-4)


def _direct_match(f1, f2, flow, valid):
    """numpy float64: softmax over all f2 pixels of <f1[p], f2[q]>/sqrt(C); cross-entropy against
    the bilinear weights of p + flow[p] on its 4 neighbours; mean over valid matches inside the map."""
    f1, f2, flow = (np.asarray(a, np.float64) for a in (f1, f2, flow))
    h, w, C = f1.shape
    logits = np.einsum("ijc,klc->ijkl", f1, f2).reshape(h, w, h * w) / np.sqrt(C)
    logp = logits - logits.max(-1, keepdims=True)
    logp -= np.log(np.exp(logp).sum(-1, keepdims=True))
    tot, cnt = 0.0, 0
    for i in range(h):
        for j in range(w):
            tx, ty = j + flow[i, j, 0], i + flow[i, j, 1]
            if not valid[i, j] or not (0 <= tx <= w - 1 and 0 <= ty <= h - 1):
                continue
            x0, y0 = int(np.floor(tx)), int(np.floor(ty))
            ax, ay = tx - x0, ty - y0
            nll = 0.0
            for dx, dy, wgt in (
                (0, 0, (1 - ax) * (1 - ay)),
                (1, 0, ax * (1 - ay)),
                (0, 1, (1 - ax) * ay),
                (1, 1, ax * ay),
            ):
                qx, qy = min(x0 + dx, w - 1), min(y0 + dy, h - 1)
                nll -= wgt * logp[i, j, qy * w + qx]
            tot += nll
            cnt += 1
    return tot / max(cnt, 1)


def test_match_loss_matches_direct_formula(x64, rng):
    h, w, C = 4, 5, 6
    f1, f2 = rng.normal(size=(h, w, C)), rng.normal(size=(h, w, C))
    flow = rng.uniform(-2, 2, size=(h, w, 2))
    valid = rng.uniform(size=(h, w)) > 0.2
    got = float(match_loss(jnp.asarray(f1), jnp.asarray(f2), jnp.asarray(flow), jnp.asarray(valid)))
    np.testing.assert_allclose(got, _direct_match(f1, f2, flow, valid), rtol=1e-9)


def test_match_loss_prefers_true_match_and_empty_mask_is_zero(rng):
    h, w, C = 4, 5, 16
    f = rng.normal(size=(h + 1, w, C)).astype(np.float32) * 3
    f1, f2 = jnp.asarray(f[:h]), jnp.asarray(f[1:])  # f2[y] = f1[y + 1]: content moves up by 1
    up = jnp.broadcast_to(jnp.asarray([0.0, -1.0], jnp.float32), (h, w, 2))
    valid = jnp.ones((h, w), bool)
    right, wrong = match_loss(f1, f2, up, valid), match_loss(f1, f2, -up, valid)
    assert float(right) < 0.1 * float(wrong)
    nan = jnp.full((h, w, 2), jnp.nan, jnp.float32)
    val, g = jax.value_and_grad(lambda a: match_loss(a, f2, nan, valid))(f1)
    assert float(val) == 0.0 and np.all(np.asarray(g) == 0)
