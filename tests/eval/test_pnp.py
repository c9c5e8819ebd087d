"""Weighted PnP: exact data recovers the pose; weights matched to anisotropic noise help."""

import numpy as np

from kltnet_jax.eval import pnp
from kltnet_jax.geometry import rotation_from_axis_angle


def _scene(rng, n=60):
    X = rng.uniform([-2, -2, 4], [2, 2, 8], size=(n, 3))
    R = rotation_from_axis_angle(rng.normal(scale=0.2, size=3))
    t = rng.normal(scale=0.3, size=3)
    Xc = X @ R.T + t
    return X, R, t, Xc[:, :2] / Xc[:, 2:]


def test_exact_recovery(rng):
    X, R, t, x = _scene(rng)
    R0 = rotation_from_axis_angle(np.array([0.03, -0.02, 0.01])) @ R
    Re, te = pnp.weighted_pnp(X, x, R0=R0, t0=t + 0.05)
    rot, tr = pnp.pose_error(Re, te, R, t)
    assert rot < 1e-6 and tr < 1e-8


def test_weights_help_on_anisotropic_noise(rng):
    errs_w, errs_i = [], []
    for _ in range(40):
        X, R, t, x = _scene(rng)
        n = len(X)
        # Each observation has a random strongly elongated covariance.
        ang = rng.uniform(0, np.pi, n)
        c, s = np.cos(ang), np.sin(ang)
        Rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
        sig = np.stack([np.full(n, 5e-3), np.full(n, 2e-4)], -1)
        Sigma = Rot @ (sig[..., :, None] ** 2 * np.eye(2)) @ np.swapaxes(Rot, -1, -2)
        noise = np.einsum("nij,nj->ni", Rot, sig * rng.normal(size=(n, 2)))
        xn = x + noise
        Rw, tw = pnp.weighted_pnp(X, xn, np.linalg.inv(Sigma), R0=R, t0=t)
        Ri, ti = pnp.weighted_pnp(X, xn, None, R0=R, t0=t)
        errs_w.append(pnp.pose_error(Rw, tw, R, t)[1])
        errs_i.append(pnp.pose_error(Ri, ti, R, t)[1])
    assert np.mean(errs_w) < 0.6 * np.mean(errs_i)


def test_default_init_from_opencv(rng):
    X, R, t, x = _scene(rng)
    Re, te = pnp.weighted_pnp(X, x)
    assert pnp.pose_error(Re, te, R, t)[1] < 1e-6
