"""Estimator proxy on hand-made scenes: exact observations give zero error, weights matched to the
noise help, rejection by normalised scale removes outliers, W = I makes every variant coincide."""

import numpy as np
import pytest

from kltnet_jax.eval import proxy
from kltnet_jax.geometry import rotation_from_axis_angle

K = np.array([[200.0, 0.0, 80.0], [0.0, 200.0, 60.0], [0.0, 0.0, 1.0]])


def _scene(rng, T=8, P=40):
    """A camera translating sideways by 5 cm a frame with small rotations, looking at points 3-6 m
    away; returns camera-to-world poses, points and their exact pixel projections."""
    T_wc = np.tile(np.eye(4), (T, 1, 1))
    for j in range(T):
        T_wc[j, :3, :3] = rotation_from_axis_angle(np.array([0.0, 0.01 * j, 0.005 * j]))
        T_wc[j, :3, 3] = [0.05 * j, 0.01 * j, 0.0]
    X = rng.uniform([-1.5, -1.0, 3.0], [1.5, 1.0, 6.0], size=(P, 3))
    T_cw = np.linalg.inv(T_wc)
    Xc = np.einsum("tij,pj->tpi", T_cw[:, :3, :3], X) + T_cw[:, None, :3, 3]
    uv = Xc[..., :2] / Xc[..., 2:] * K[[0, 1], [0, 1]] + K[:2, 2]
    return T_wc, X, uv


def _aniso_noise(rng, shape, sig_big, sig_small):
    """Pixel noise with a random elongated covariance per observation, and the matching weights for
    normalised-coordinate residuals (W = Sigma_n^-1, Sigma_n = Sigma_px / f^2)."""
    ang = rng.uniform(0, np.pi, shape)
    c, s = np.cos(ang), np.sin(ang)
    Rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
    sig = np.stack([np.full(shape, sig_big), np.full(shape, sig_small)], -1)
    noise = np.einsum("...ij,...j->...i", Rot, sig * rng.normal(size=shape + (2,)))
    Sigma_n = Rot @ (sig[..., :, None] ** 2 * np.eye(2)) @ np.swapaxes(Rot, -1, -2) / K[0, 0] ** 2
    W = np.linalg.inv(Sigma_n)
    return noise, W / np.median(np.trace(W, axis1=-2, axis2=-1))


def test_exact_observations_give_zero_error(rng):
    T_wc, X, uv = _scene(rng)
    T, P = uv.shape[:2]
    valid = np.ones((T, P), bool)
    W = rng.uniform(0.5, 2.0, (T, P, 1, 1)) * np.eye(2)
    tri = proxy.triangulation_errors(uv, valid, W, K, T_wc, X)
    assert len(tri["track"]) == P
    for v in proxy.VARIANTS:
        assert np.max(tri[f"{v}/err"]) < 1e-8
    pnp = proxy.pnp_errors(uv, valid, W, K, T_wc, X)
    assert len(pnp["frame"]) == T - 1  # frame 0 is the detection and is skipped
    for v in proxy.VARIANTS:
        # pose_error takes an arccos near 1: its resolution is ~sqrt(eps) rad, about 1e-6 degrees.
        assert np.max(pnp[f"{v}/rot_deg"]) < 1e-5 and np.max(pnp[f"{v}/trans"]) < 1e-8


def test_matched_anisotropic_weights_help(rng):
    """Noise of 1.5 px along a random direction and 0.05 px across it: the weighted minimiser uses
    the precise direction of each observation, W = I averages the sloppy one in."""
    T_wc, X, uv = _scene(rng, T=10, P=80)
    T, P = uv.shape[:2]
    noise, W = _aniso_noise(rng, (T, P), 1.5, 0.05)
    obs = uv + noise
    valid = np.ones((T, P), bool)
    tri = proxy.triangulation_proxy(obs, valid, W, K, T_wc, X)
    assert tri["weighted/err_median"] < 0.6 * tri["identity/err_median"]
    pnp = proxy.pnp_proxy(obs, valid, W, K, T_wc, X)
    assert pnp["weighted/rot_deg_median"] < 0.6 * pnp["identity/rot_deg_median"]
    assert pnp["weighted/trans_median"] < 0.6 * pnp["identity/trans_median"]


def test_converged_triangulation_ignores_global_weight_scale(rng):
    """The minimiser of sum_j r_j^T W_j r_j does not change when every W_j is scaled alike."""
    T_wc, X, uv = _scene(rng)
    noise, W = _aniso_noise(rng, uv.shape[:2], 1.0, 0.1)
    valid = np.ones(uv.shape[:2], bool)
    a = proxy.triangulation_errors(uv + noise, valid, W, K, T_wc, X)
    b = proxy.triangulation_errors(uv + noise, valid, 10.0 * W, K, T_wc, X)
    np.testing.assert_allclose(a["weighted/err"], b["weighted/err"], rtol=1e-5, atol=1e-9)


def test_rejection_by_normalised_scale_removes_outliers(rng):
    """A fifth of the observations are off by 8 px and flagged by a small trace(W): rejecting them
    beats keeping them, with or without the weights; W = I alone cannot tell them apart."""
    T_wc, X, uv = _scene(rng, T=10, P=60)
    T, P = uv.shape[:2]
    obs = uv + 0.1 * rng.normal(size=uv.shape)
    bad = rng.uniform(size=(T, P)) < 0.2
    bad[:2] = False  # keep two clean views so every track stays triangulable
    obs[bad] += 8.0 * rng.choice([-1.0, 1.0], size=(int(bad.sum()), 2))
    W = np.where(bad[..., None, None], 0.05, 1.0) * np.eye(2)
    valid = np.ones((T, P), bool)
    tri = proxy.triangulation_proxy(obs, valid, W, K, T_wc, X, reject_scale=0.25)
    assert tri["identity_rej/err_median"] < 0.3 * tri["identity/err_median"]
    assert tri["weighted_rej/err_median"] < 0.3 * tri["identity/err_median"]
    e = proxy.triangulation_errors(obs, valid, W, K, T_wc, X, reject_scale=0.25)
    np.testing.assert_array_equal(e["n_obs"] - e["n_obs_rej"], bad[1:].sum(axis=0)[e["track"].astype(int)])
    pnp = proxy.pnp_proxy(obs, valid, W, K, T_wc, X, reject_scale=0.25)
    assert pnp["identity_rej/rot_deg_median"] < 0.3 * pnp["identity/rot_deg_median"]


def test_identity_weights_make_variants_coincide_and_lost_tracks_drop_out(rng):
    T_wc, X, uv = _scene(rng)
    T, P = uv.shape[:2]
    obs = uv + 0.3 * rng.normal(size=uv.shape)
    valid = np.ones((T, P), bool)
    valid[3:, :5] = False  # lost at frame 3: only frames 1, 2 may be used
    valid[5, 5:10] = False  # a gap means lost for good, even if "valid" again later
    W = np.broadcast_to(np.eye(2), (T, P, 2, 2))
    e = proxy.triangulation_errors(obs, valid, W, K, T_wc, X)
    for v in proxy.VARIANTS[1:]:
        np.testing.assert_allclose(e[f"{v}/err"], e["identity/err"], rtol=1e-9, atol=1e-12)
    n_obs = dict(zip(e["track"].astype(int), e["n_obs"]))
    assert n_obs[0] == 2 and n_obs[7] == 4 and n_obs[20] == T - 1
    mask = np.zeros(P, bool)
    mask[10:] = True
    e2 = proxy.triangulation_errors(obs, valid, W, K, T_wc, X, track_mask=mask)
    assert e2["track"].min() >= 10


def test_summaries_define_their_keys_and_handle_nothing_scored(rng):
    T_wc, X, uv = _scene(rng, T=4, P=3)
    valid = np.ones(uv.shape[:2], bool)
    W = np.broadcast_to(np.eye(2), uv.shape[:2] + (2, 2))
    s = proxy.pnp_proxy(uv, valid, W, K, T_wc, X)  # 3 points < min_points: no frame is scored
    assert s["n"] == 0 and np.isnan(s["weighted/rot_deg_median"])
    s = proxy.triangulation_proxy(uv, valid, W, K, T_wc, X)
    assert s["n"] == 3
    assert set(s) == {"n"} | {
        f"{v}/{q}_{a}" for v in proxy.VARIANTS for q in ("err", "rel_err") for a in ("median", "mean")
    }
    both = proxy.concat_errors([proxy.triangulation_errors(uv, valid, W, K, T_wc, X)] * 2)
    assert proxy.summarize_errors(both)["n"] == 6
    with pytest.raises(ValueError):
        proxy.pnp_errors(uv, valid, W, K, T_wc, X, min_points=3)
