"""Triangulation: DLT vs OpenCV, optimistix vs a hand-written loop vs scipy, gradients, masks,
degenerate inputs and argument checking.

Most tests run in float64 (``x64``) against outside oracles, with many tracks through one vmap.
"""

from __future__ import annotations

import functools
from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import jaxtyping
import lineax as lx
import numpy as np
import optimistix as optx
import pytest
import scipy.optimize

from kltnet_jax.geometry import (
    FixedDampedGaussNewton,
    sqrtm_psd_2x2,
    triangulate,
    triangulate_reference,
    triangulate_result,
    triangulation_loss,
    whitened_residuals,
)
from kltnet_jax.geometry import _triangulation as tri_mod
from kltnet_jax.geometry import triangulation_loss as _triangulation_loss


def _reference(x, R, t, W, mask=None, *, iterations, damping=0.1):
    if mask is None:
        mask = np.ones(x.shape[:-1], bool)
    f = lambda a, b, c, d, m: triangulate_reference(a, b, c, d, m, iterations=iterations, damping=damping)
    return np.asarray(jax.jit(jax.vmap(f))(x, R, t, W, mask))


class _UnitStepGaussNewton(optx.AbstractGaussNewton):
    """The construction one would write without reading the source: LearningRate(1.0)."""

    rtol: float = 0.0
    atol: float = 0.0
    norm: object = optx.max_norm
    descent: optx.DampedNewtonDescent = optx.DampedNewtonDescent(lx.Normal(lx.Cholesky()))
    search: optx.LearningRate = optx.LearningRate(1.0)
    verbose: object = staticmethod(lambda **kw: None)


# --- forward ------------------------------------------------------------------------------------


def test_two_view_dlt_matches_opencv(x64, rng, scenes):
    x, R, t, P, _ = scenes.make(rng, 50, 2, noise=2e-3)
    ours = np.asarray(triangulate(x, R, t, iterations=0))
    for b in range(50):
        M = [np.concatenate([R[b, j], t[b, j][:, None]], 1) for j in range(2)]
        h = cv2.triangulatePoints(M[0], M[1], x[b, 0][:, None], x[b, 1][:, None])[:, 0]
        np.testing.assert_allclose(ours[b], h[:3] / h[3], rtol=1e-9, atol=1e-9)
    # Noise is real: the DLT point is not the ground truth, so the comparison means something.
    assert np.abs(ours - P).max() > 1e-3


@pytest.mark.parametrize("iterations", [1, 2, 5])
def test_optimistix_matches_hand_loop(x64, rng, scenes, iterations):
    """Same DLT, same damping, same number of updates: identical to round-off."""
    x, R, t, _, _ = scenes.make(rng, 16, 5, noise=3e-3)
    W = scenes.weights(rng, x.shape[:-1], scale=30.0)
    mask = rng.uniform(size=x.shape[:-1]) > 0.2
    mask[:, :2] = True
    ours = np.asarray(triangulate(x, R, t, W, mask, iterations=iterations))
    ref = _reference(x, R, t, W, mask, iterations=iterations)
    np.testing.assert_allclose(ours, ref, rtol=1e-9, atol=1e-9)
    # The updates move the point: the match is not just DLT == DLT.
    dlt = np.asarray(triangulate(x, R, t, W, mask, iterations=0))
    assert np.abs(ours - dlt).max() > 1e-6


def test_step_counting_and_damping_parameterisation(x64, rng, scenes):
    """Guards the two optimistix facts the solver relies on.

    (1) max_steps = k performs k - 1 updates (the first step only evaluates);
    (2) DampedNewtonDescent's damping is 1 / step_size: LearningRate(1.0) means damping 1.
    """
    x, R, t, _, _ = scenes.make(rng, 1, 5, noise=3e-3)
    x, R, t = x[0], R[0], t[0]
    W = scenes.weights(rng, (5,), scale=10.0)
    args = (jnp.asarray(x), jnp.asarray(R), jnp.asarray(t), sqrtm_psd_2x2(jnp.asarray(W)))
    ref = jax.jit(triangulate_reference, static_argnames=("iterations", "damping"))
    P0 = ref(x, R, t, W, iterations=0)

    def solve(solver, max_steps):
        return optx.least_squares(
            whitened_residuals,
            solver,
            P0,
            args,
            max_steps=max_steps,
            throw=False,
            adjoint=optx.RecursiveCheckpointAdjoint(),
        )

    for k in (3,):
        sol = solve(FixedDampedGaussNewton(0.1), k)
        np.testing.assert_allclose(sol.value, ref(x, R, t, W, iterations=k - 1), rtol=1e-10, atol=1e-12)
        assert int(sol.stats["num_steps"]) == k  # never stopped early by the tolerances
    unit_step = _UnitStepGaussNewton()
    np.testing.assert_allclose(
        solve(unit_step, 3).value,
        ref(x, R, t, W, iterations=2, damping=1.0),
        rtol=1e-10,
    )


@pytest.mark.parametrize("solver", ["normal_cholesky", "normal_lu"])
def test_linear_solver_choices_agree(x64, rng, scenes, solver):
    solvers = {
        "normal_cholesky": lx.Normal(lx.Cholesky()),
        "qr": lx.AutoLinearSolver(well_posed=None),
        "normal_lu": lx.Normal(lx.LU()),
    }
    x, R, t, _, _ = scenes.make(rng, 16, 5, noise=3e-3)
    W = scenes.weights(rng, x.shape[:-1], scale=30.0)
    ours = triangulate(x, R, t, W, linear_solver=solvers[solver])
    np.testing.assert_allclose(ours, _reference(x, R, t, W, iterations=2), rtol=1e-9, atol=1e-9)


def test_converges_to_scipy_least_squares(x64, rng, scenes):
    x, R, t, _, _ = scenes.make(rng, 8, 5, noise=5e-3, baseline=1.0)
    W = scenes.weights(rng, x.shape[:-1], scale=100.0)
    ours = np.asarray(triangulate(x, R, t, W, iterations=60, damping=1e-3))
    S = np.asarray(sqrtm_psd_2x2(jnp.asarray(W)))
    for b in range(8):

        def res(P, b=b):
            Xc = np.einsum("nij,j->ni", R[b], P) + t[b]
            return np.einsum("nij,nj->ni", S[b], x[b] - Xc[:, :2] / Xc[:, 2:]).ravel()

        ref = scipy.optimize.least_squares(res, np.array([0.0, 0.0, 5.0]), xtol=1e-15, ftol=1e-15, gtol=1e-15).x
        np.testing.assert_allclose(ours[b], ref, rtol=1e-7, atol=1e-8)


def test_correct_weights_beat_identity(x64, rng, scenes):
    """Anisotropic Gaussian noise x_j + e_j, e_j ~ N(0, Sigma_j): W_j = Sigma_j^-1 is the ML weighting,
    so its mean 3D error is lower than isotropic weights of the same trace (fixed seed, 2000 tracks)."""
    rng = np.random.default_rng(1234)
    x, R, t, P, x_clean = scenes.make(rng, 2000, 8, baseline=1.0)
    a = rng.uniform(0, np.pi, size=x.shape[:-1])
    sig = np.stack([rng.uniform(0.2, 1.0, a.shape), rng.uniform(3.0, 6.0, a.shape)], -1) * 1e-3
    c, s = np.cos(a), np.sin(a)
    Rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
    L = Rot * sig[..., None, :]  # Sigma = L L^T
    x = x_clean + np.einsum("bnij,bnj->bni", L, rng.normal(size=x_clean.shape))
    Sigma_inv = np.linalg.inv(L @ np.swapaxes(L, -1, -2))
    iso = np.trace(Sigma_inv, axis1=-2, axis2=-1)[..., None, None] / 2 * np.eye(2)
    err = {}
    for name, W in (("sigma_inv", Sigma_inv), ("iso", iso)):
        Ps = np.asarray(triangulate(x, R, t, W, iterations=10))
        err[name] = np.linalg.norm(Ps - P, axis=-1).mean()
    assert err["sigma_inv"] < 0.9 * err["iso"], err


def test_batch_dims_and_iterations_zero(x64, rng, scenes):
    x, R, t, _, _ = scenes.make(rng, 16, 5, noise=2e-3)
    W = scenes.weights(rng, x.shape[:-1], scale=10.0)
    flat = np.asarray(triangulate(x, R, t, W))
    nested = triangulate(
        x.reshape(2, 8, 5, 2), R.reshape(2, 8, 5, 3, 3), t.reshape(2, 8, 5, 3), W.reshape(2, 8, 5, 2, 2)
    )
    assert nested.shape == (2, 8, 3)
    np.testing.assert_allclose(np.asarray(nested).reshape(16, 3), flat, rtol=1e-12)
    single = triangulate(x[0], R[0], t[0], W[0])
    assert single.shape == (3,)
    np.testing.assert_allclose(single, flat[0], rtol=1e-12)
    res = triangulate_result(x, R, t, W, iterations=0)
    np.testing.assert_array_equal(res.point, res.point_dlt)


# float32 against the float64 reference loop.  The float32 rounding error of the default two
# updates is a few 1e-6 (points at depth ~5); one or three updates land 1e-3 to 1e-2 away from
# the two-update point in this scene.  The tolerance sits between the two (allowed error
# 3e-5 + 3e-5 * |P| ~ 1.8e-4), so the test also rejects a wrong default iteration count.
_F32_TOL = dict(rtol=3e-5, atol=3e-5)


def test_float32_default_path(rng, scenes):
    x, R, t, _, _ = scenes.make(rng, 16, 5, noise=2e-3)
    W = scenes.weights(rng, x.shape[:-1], scale=30.0)
    f32 = [jnp.asarray(a, jnp.float32) for a in (x, R, t, W)]
    res = triangulate_result(*f32)
    assert res.point.dtype == jnp.float32 and bool(jnp.all(res.valid))
    with jax.enable_x64(True):
        ref = {it: _reference(x, R, t, W, iterations=it) for it in (1, 2, 3)}
    np.testing.assert_allclose(res.point, ref[2], **_F32_TOL)
    # The scene tells the iteration counts apart at this tolerance: the one- and three-update
    # points are far outside it (the worst track by more than 10x the allowed error).
    for wrong in (1, 3):
        excess = np.abs(ref[wrong] - ref[2]) / (_F32_TOL["atol"] + _F32_TOL["rtol"] * np.abs(ref[2]))
        assert excess.max() > 10, (wrong, excess.max())


def test_small_baseline_depth_curvature_is_visible(x64, rng, scenes):
    """At small baselines the depth direction's curvature is far below the damping, so two damped
    updates barely move the point; scaling W up (same minimiser) lets them move it further."""
    x, R, t, P, _ = scenes.make(rng, 200, 5, baseline=0.05, noise=1e-3)
    res = triangulate_result(x, R, t, iterations=2)
    eig = np.asarray(res.normal_eigenvalues)
    assert np.median(eig[:, 0]) < 0.1 < np.median(eig[:, 1])  # depth << damping << lateral
    # Converged minimiser, reached from the same DLT point.
    P_min = np.asarray(triangulate(x, R, t, iterations=80, damping=1e-6))
    dlt = np.asarray(res.point_dlt)
    moved = lambda W: np.linalg.norm(np.asarray(triangulate(x, R, t, W, iterations=2)) - dlt, axis=-1)
    eye = np.broadcast_to(np.eye(2), x.shape[:-1] + (2, 2))
    gap = np.linalg.norm(P_min - dlt, axis=-1)
    frac_1 = np.median(moved(eye) / gap)
    frac_1000 = np.median(moved(1000 * eye) / gap)
    assert frac_1 < 0.1 and frac_1000 > 0.3 and frac_1000 > 10 * frac_1, (frac_1, frac_1000)


# --- gradients ----------------------------------------------------------------------------------
# One loss, jitted once per static configuration and shared by the tests below (all use
# 8 tracks x 5 views), so the suite compiles each backward pass once.

_STATIC = ("iterations", "adjoint", "dlt_gradient")


@functools.partial(jax.jit, static_argnames=_STATIC)
def _loss(x, W, damping, R, t, mask, target, *, iterations=2, adjoint="unrolled", dlt_gradient=False):
    """Smooth term (distance to a target) plus the paper's L1 loss: both kinds of training signal."""
    P = triangulate(
        x, R, t, W, mask, iterations=iterations, damping=damping, adjoint=adjoint, dlt_gradient=dlt_gradient
    )
    return jnp.sum((P - target) ** 2) + jnp.sum(triangulation_loss(x, P, R, t, mask))


_grad_jit = jax.jit(jax.grad(_loss, argnums=(0, 1, 2)), static_argnames=_STATIC)


def _grad(*args, iterations=2, adjoint="unrolled", dlt_gradient=False):
    # Always pass every static argument: jit caches "omitted" and "passed" separately.
    return _grad_jit(*args, iterations=iterations, adjoint=adjoint, dlt_gradient=dlt_gradient)


def _track_set(rng, scenes, *, scale=3.0, baseline=0.5):
    x, R, t, P, _ = scenes.make(rng, 8, 5, noise=3e-3, baseline=baseline)
    W = scenes.weights(rng, x.shape[:-1], scale=scale)
    return x, W, np.float64(0.1), R, t, np.ones(x.shape[:-1], bool), P + 0.05


def _directional_fd(f, a, v, eps=1e-6):
    return (float(f(a + eps * v)) - float(f(a - eps * v))) / (2 * eps)


@pytest.mark.parametrize("dlt_gradient", [True, False])
def test_unrolled_gradients_match_finite_differences(x64, rng, scenes, dlt_gradient):
    """Central differences along random directions, for x and W (float64)."""
    x, W, d, R, t, m, target = _track_set(rng, scenes)
    kw = dict(dlt_gradient=dlt_gradient)
    gx, gW, _ = _grad(x, W, d, R, t, m, target, **kw)
    for _ in range(3):
        vW = rng.normal(size=W.shape)
        vW = vW + np.swapaxes(vW, -1, -2)  # symmetric perturbations keep W a weight matrix
        fd = _directional_fd(lambda w: _loss(x, w, d, R, t, m, target, **kw), W, vW)
        np.testing.assert_allclose(np.sum(gW * vW), fd, rtol=1e-6)
        vx = rng.normal(size=x.shape)
        if dlt_gradient:
            fd = _directional_fd(lambda a: _loss(a, W, d, R, t, m, target, **kw), x, vx)
        else:
            # With the DLT gradient stopped, the x-gradient is that of the updates from a frozen
            # DLT point: differentiate exactly that with the hand-written loop.
            P0 = np.asarray(triangulate(x, R, t, W, m, iterations=0))
            fd = _directional_fd(lambda a, P0=P0: _frozen_loss(a, W, R, t, m, target, P0), x, vx)
        np.testing.assert_allclose(np.sum(gx * vx), fd, rtol=1e-6)


@jax.jit
def _frozen_loss(x, W, R, t, mask, target, P0):
    from kltnet_jax.geometry._reference import gauss_newton_step

    def one(x, W, R, t, P):
        for _ in range(2):
            P = gauss_newton_step(P, x, R, t, W, jnp.asarray(0.1))
        return P

    P = jax.vmap(one)(x, W, R, t, P0)
    return jnp.sum((P - target) ** 2) + jnp.sum(triangulation_loss(x, P, R, t, mask))


def test_scale_identity_unrolled(x64, rng, scenes):
    """P*(c W, c lambda) = P*(W, lambda) (every update is invariant), so d/dc at c = 1 gives
    sum_j <dL/dW_j, W_j> = -lambda dL/dlambda; both sides are far from zero."""
    x, W, d, R, t, m, target = _track_set(rng, scenes, baseline=0.2)
    _, gW, gd = _grad(x, W, d, R, t, m, target)
    lhs = float(np.sum(np.asarray(gW) * W))
    np.testing.assert_allclose(lhs, -d * float(gd), rtol=1e-8)
    assert abs(lhs) > 1e-3 * float(np.linalg.norm(gW) * np.linalg.norm(W))
    # The written-out loop and optimistix's checkpointed while loop give the same derivative.
    for g, g_ckpt in zip((gW, gd), _grad(x, W, d, R, t, m, target, adjoint="checkpointed")[1:]):
        np.testing.assert_allclose(g, g_ckpt, rtol=1e-10, atol=1e-14)


def test_implicit_adjoint_at_convergence_is_scale_blind(x64, rng, scenes):
    """At the minimiser, d/dc P*(c W) = 0, so <dL/dW, W> (the derivative w.r.t. a global scale)
    vanishes for the implicit adjoint; its gradient is the limit of the unrolled one."""
    x, W, _, R, t, m, target = _track_set(rng, scenes, scale=50.0, baseline=1.0)
    d = np.float64(1e-4)
    kw = dict(iterations=40)
    _, gW_impl, _ = _grad(x, W, d, R, t, m, target, adjoint="implicit", **kw)
    _, gW_unr, _ = _grad(x, W, d, R, t, m, target, adjoint="unrolled", **kw)
    norm = float(np.linalg.norm(gW_impl) * np.linalg.norm(W))
    # The L1 term depends on W only through P*, so the whole scale derivative must vanish.
    assert abs(float(np.sum(gW_impl * W))) < 1e-7 * norm
    np.testing.assert_allclose(gW_impl, gW_unr, rtol=1e-4, atol=1e-6 * float(np.abs(gW_unr).max()))
    # The paper's two-update solver does see the scale.
    _, gW_two, _ = _grad(x, W, np.float64(0.1), R, t, m, target)
    assert abs(float(np.sum(gW_two * W))) > 1e-3 * float(np.linalg.norm(gW_two) * np.linalg.norm(W))


# --- masks and degenerate inputs -----------------------------------------------------------------


def test_masked_view_equals_removed_view(x64, rng, scenes):
    x, R, t, P, _ = scenes.make(rng, 8, 6, noise=3e-3)
    W = scenes.weights(rng, x.shape[:-1], scale=3.0)
    mask = np.ones(x.shape[:-1], bool)
    mask[:, 2] = False
    x_junk = x.copy()
    x_junk[:, 2] = np.nan  # a lost observation may hold anything
    keep = [0, 1, 3, 4, 5]
    d, target = np.float64(0.1), P + 0.05
    gx_mask, gW_mask, _ = _grad(x_junk, W, d, R, t, mask, target)
    rm = (x[:, keep], W[:, keep], d, R[:, keep], t[:, keep], mask[:, keep], target)
    gx_rm, gW_rm, _ = _grad(*rm)
    np.testing.assert_allclose(gx_mask[:, keep], gx_rm, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(gW_mask[:, keep], gW_rm, rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(gx_mask[:, 2], 0.0)
    np.testing.assert_array_equal(gW_mask[:, 2], 0.0)
    np.testing.assert_allclose(
        triangulate(x_junk, R, t, W, mask),
        triangulate(x[:, keep], R[:, keep], t[:, keep], W[:, keep]),
        rtol=1e-12,
    )


def _degenerate_tracks(rng, scenes):
    """Eight tracks of 5 views: six degenerate ones (named) and two ordinary ones."""
    x, R, t, P, _ = scenes.make(rng, 8, 5, noise=1e-3)
    W = np.broadcast_to(np.eye(2), x.shape[:-1] + (2, 2)).copy()
    m = np.ones(x.shape[:-1], bool)
    names = ["zero_baseline", "single_view", "at_infinity", "behind_camera", "zero_weights", "all_masked"]
    # Zero baseline: every camera at the same centre (rotations differ).
    t[0] = -np.einsum("nij,j->ni", R[0], np.array([0.3, -0.2, 0.1]))
    # A single unmasked view.
    m[1, 1:] = False
    # Point at infinity: pure translation, identical rays.
    R[2] = np.eye(3)
    x[2] = np.array([0.1, -0.05])
    # Point behind every camera: observations of a point at negative depth.
    R[3] = np.eye(3)
    t[3] = np.stack([np.array([0.1 * j, 0.05 * j, 0.0]) for j in range(5)])
    Xc = np.array([0.2, 0.1, -5.0]) + t[3]
    x[3] = Xc[:, :2] / Xc[:, 2:]
    # All weights zero; everything masked.
    W[4] = 0.0
    m[5] = False
    return names, (x, W, np.float64(0.1), R, t, m, P + 0.05)


@pytest.mark.parametrize("adjoint,dlt_gradient", [("unrolled", False), ("unrolled", True), ("implicit", False)])
def test_degenerate_inputs_finite_values_and_grads(x64, rng, scenes, adjoint, dlt_gradient):
    names, args = _degenerate_tracks(rng, scenes)
    x, W, d, R, t, m, _ = args
    kw = dict(adjoint=adjoint, dlt_gradient=dlt_gradient)
    res = triangulate_result(x, R, t, W, m, **kw)
    gx, gW, gd = _grad(*args, **kw)
    for k, name in enumerate(names):
        assert np.all(np.isfinite(res.point[k])), name
        assert np.all(np.isfinite(res.normal_eigenvalues[k])), name
        assert not bool(res.valid[k]), name
        assert np.all(np.isfinite(gx[k])) and np.all(np.isfinite(gW[k])), name
    assert bool(jnp.all(res.valid[6:]))
    assert np.isfinite(float(gd))


def test_valid_for_ordinary_tracks(x64, rng, scenes):
    x, R, t, _, _ = scenes.make(rng, 16, 5, noise=1e-3)
    res = triangulate_result(x, R, t)
    assert bool(jnp.all(res.valid))
    np.testing.assert_array_equal(res.num_views, 5)
    assert np.all(np.asarray(res.depths) > 0)
    assert np.all(np.asarray(res.cost) <= np.asarray(res.dlt_cost) + 1e-15)


def test_triangulation_loss(x64, rng, scenes):
    triangulation_loss = jax.jit(_triangulation_loss)
    x, R, t, P, x_clean = scenes.make(rng, 5, 4)
    np.testing.assert_allclose(triangulation_loss(x_clean, P, R, t), 0.0, atol=1e-12)
    shifted = x_clean.copy()
    shifted[:, 0] += np.array([1e-2, -2e-2])
    mask = np.ones((5, 4), bool)
    np.testing.assert_allclose(triangulation_loss(shifted, P, R, t, mask), 3e-2 / 4, rtol=1e-9)
    mask[:, 0] = False
    np.testing.assert_allclose(triangulation_loss(shifted, P, R, t, mask), 0.0, atol=1e-12)
    # Behind the camera: finite loss and gradient.
    g = jax.jit(jax.grad(lambda p: jnp.sum(triangulation_loss(x_clean, p, R, t))))(-P)
    assert np.all(np.isfinite(g)) and np.isfinite(float(jnp.sum(triangulation_loss(x_clean, -P, R, t))))


# --- argument checking ---------------------------------------------------------------------------


def _good(rng, scenes):
    x, R, t, _, _ = scenes.make(rng, 2, 3)
    return dict(x=x, R=R, t=t, W=np.broadcast_to(np.eye(2), (2, 3, 2, 2)).copy(), mask=np.ones((2, 3), bool))


def _bad_cases():
    def nan_at(name, val=np.nan):
        def f(a):
            a[name] = a[name].copy()
            a[name].flat[0] = val

        return f

    def set_(name, fn):
        def f(a):
            a[name] = fn(a)

        return f

    return {
        "x_last_dim": ("x", set_("x", lambda a: a["x"][..., :1])),
        "x_1d": ("x", set_("x", lambda a: a["x"][0, 0])),
        "R_shape": ("R", set_("R", lambda a: a["R"][..., :2])),
        "t_views": ("t", set_("t", lambda a: a["t"][:, :2])),
        "R_views": ("R", set_("R", lambda a: a["R"][:, :2])),
        "W_shape": ("W", set_("W", lambda a: a["W"][..., 0])),
        "mask_views": ("mask", set_("mask", lambda a: a["mask"][:, :1])),
        "mask_dtype": ("mask", set_("mask", lambda a: a["mask"].astype(np.float64))),
        "R_nan": ("R", nan_at("R")),
        "t_inf": ("t", nan_at("t", np.inf)),
        "iterations": ("iterations", set_("iterations", lambda a: -1)),
        "iterations_float": ("iterations", set_("iterations", lambda a: 2.0)),
        "damping": ("damping", set_("damping", lambda a: -0.1)),
        "adjoint": ("adjoint", set_("adjoint", lambda a: "forward")),
    }


@pytest.mark.parametrize("case", list(_bad_cases()))
def test_bad_input_raises_naming_argument(rng, scenes, monkeypatch, case):
    name, edit = _bad_cases()[case]
    args = _good(rng, scenes)
    args.update(iterations=2, damping=0.1, adjoint="unrolled")
    edit(args)

    def no_trace(*a, **k):  # nothing may be traced before the arguments are checked
        raise AssertionError("traced before validation")

    monkeypatch.setattr(tri_mod, "_batched", no_trace)
    # Under the jaxtyping import hook (STYLE.md) the annotation check fires first, naming the
    # parameter too; without it our own check raises ValueError.
    with pytest.raises((ValueError, jaxtyping.TypeCheckError), match=rf"\b{name}\b"):
        triangulate(
            args["x"],
            args["R"],
            args["t"],
            args["W"],
            args["mask"],
            iterations=args["iterations"],
            damping=args["damping"],
            adjoint=args["adjoint"],
        )


def test_traced_poses_skip_value_check_but_shapes_are_checked(rng, scenes):
    args = _good(rng, scenes)
    f = jax.jit(lambda R: triangulate(args["x"], R, args["t"]))
    assert f(args["R"]).shape == (2, 3)
    with pytest.raises((ValueError, jaxtyping.TypeCheckError), match=r"\bR\b"):
        jax.jit(lambda R: triangulate(args["x"], R[..., :2], args["t"]))(args["R"])


def test_ill_conditioned_training_track_has_finite_gradients():
    """Regression: a stage-2 batch from data_gen (an untrained refiner reporting the same position
    in all 23 views of a moving camera) put the DLT point behind the cameras with a view just in
    front of one; with float32 Cholesky on the normal equations the cotangent solve went
    non-finite and lineax raised inside the training step.  The default QR path must give finite
    values and gradients, flagged invalid."""
    d = np.load(Path(__file__).parent / "data" / "ill_conditioned_track.npz")
    x, W, R, t = (jnp.asarray(d[k], jnp.float32) for k in ("x", "W", "R", "t"))
    m = jnp.asarray(d["m"], bool)

    def loss(x1, W1):
        P = triangulate(x1, R, t, W1, m)
        return triangulation_loss(x1, P, R, t, m)

    value, (gx, gW) = jax.value_and_grad(loss, argnums=(0, 1))(x, W)
    assert np.isfinite(float(value))
    assert np.all(np.isfinite(np.asarray(gx))) and np.all(np.isfinite(np.asarray(gW)))
    assert not bool(triangulate_result(x, R, t, W, m).valid)
