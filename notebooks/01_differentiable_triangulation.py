# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#     notebook_metadata_filter: -jupytext.text_representation.jupytext_version
#     text_representation:
#       extension: .py
#       format_name: percent
#       format_version: '1.3'
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Differentiable triangulation: DLT, damped Gauss-Newton, and what the weights' scale does
#
# `kltnet_jax.geometry.triangulate` is the layer that supervises KLTNet's confidence weights: a DLT
# initialisation followed by a fixed number of damped Gauss-Newton updates of
#
# $$E(P) = \sum_j (x_j - \Pi_j(P))^\top W_j\, (x_j - \Pi_j(P)),\qquad
# P \leftarrow P + \Big(\sum_j J_j^\top W_j J_j + \lambda I\Big)^{-1} \sum_j J_j^\top W_j\,(x_j - \Pi_j(P)).$$
#
# This notebook looks at four things on synthetic tracks:
#
# 1. DLT against damped Gauss-Newton: error against the number of updates;
# 2. unrolled against implicit gradients, and the *scale identity*
#    $\sum_j \langle \partial L/\partial W_j, W_j\rangle = -\lambda\, \partial L/\partial\lambda$;
# 3. what the damping does to the learnability of the weights' global scale (the small-baseline
#    depth direction);
# 4. anisotropic weights against anisotropic noise.
#
# Conventions (DESIGN.md): `x` are normalised image coordinates $K^{-1}[u, v, 1]$, poses are
# world-to-camera $(R_j, t_j)$ with $X_c = R_j P + t_j$. Runs in well under a minute on a CPU; most
# of that is compiling the solver for each iteration count.

# %%
# %matplotlib inline
import time

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

from kltnet_jax import geometry as geo
from kltnet_jax.viz import ablation_bars_figure

jax.config.update("jax_enable_x64", True)  # float64: the scale identity below then holds to rounding error
t_start = time.perf_counter()

# %% [markdown]
# ## A synthetic scene
#
# Points 3-6 m in front of a row of six cameras spread over a 0.5 m baseline (small random
# rotations), focal length $F = 300$ px. Pixel noise is anisotropic: standard deviations of 3 px and
# 0.5 px along a random direction per observation, covariance $\Sigma_j$ (pixels). In normalised
# coordinates the covariance is $\Sigma_j / F^2$, so the statistically right weight is
# $W_j = F^2 \Sigma_j^{-1}$, with a scale ($\operatorname{tr} W / 2$) around $2 \cdot 10^5$.
# KLTNet's weights are dimensionless and divided by their training-set median scale, so they live
# near scale 1: `W_unit` below is $\Sigma^{-1}$ with that normalisation. The two differ *only* by a
# global factor, so they have the same minimiser.

# %%
F = 300.0  # pixels per normalised unit


def make_scene(rng, n_tracks=300, n_views=6, baseline=0.5, depth=(3.0, 6.0)):
    # Same cameras for every track, broadcast so each track is an independent problem.
    P = np.column_stack(
        [
            rng.uniform(-1.0, 1.0, n_tracks),
            rng.uniform(-0.7, 0.7, n_tracks),
            rng.uniform(*depth, n_tracks),
        ]
    )
    centres = np.zeros((n_views, 3))
    centres[:, 0] = np.linspace(-baseline / 2, baseline / 2, n_views)
    R_world_cam = geo.rotation_from_axis_angle(rng.normal(0.0, np.deg2rad(2.0), (n_views, 3)))
    T_cam_world = geo.invert_pose(geo.make_pose(R_world_cam, centres))
    R = np.broadcast_to(T_cam_world[:, :3, :3], (n_tracks, n_views, 3, 3)).copy()
    t = np.broadcast_to(T_cam_world[:, :3, 3], (n_tracks, n_views, 3)).copy()
    x, _ = geo.project(P[:, None, :], R, t)
    return P, R, t, x


def random_covariances(rng, shape, sigmas=(3.0, 0.5)):
    # Pixel covariances R diag(s0^2, s1^2) R^T with a uniformly random orientation.
    a = rng.uniform(0.0, np.pi, shape)
    c, s = np.cos(a), np.sin(a)
    rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
    return rot @ np.diag(np.square(sigmas)) @ np.swapaxes(rot, -1, -2)


def add_noise(rng, x, Sigma_px):
    n_px = np.einsum("...ij,...j->...i", np.linalg.cholesky(Sigma_px), rng.normal(size=x.shape))
    return x + n_px / F


rng = np.random.default_rng(0)
P_true, R, t, x_clean = make_scene(rng)
N, V = x_clean.shape[:2]
Sigma_px = random_covariances(rng, (N, V))
x_noisy = add_noise(rng, x_clean, Sigma_px)

W_info = F**2 * np.linalg.inv(Sigma_px)  # inverse covariance in normalised units
scale = np.trace(W_info, axis1=-2, axis2=-1) / 2  # s of W = s R diag(beta, 1 - beta) R^T
W_unit = W_info / np.median(scale)  # KLTNet-like: median scale 1
W_iso = np.mean(scale) * np.broadcast_to(np.eye(2), (N, V, 2, 2))  # isotropic, same scale


def mean_error(P):
    return float(np.mean(np.linalg.norm(np.asarray(P) - P_true, axis=-1)))


print(f"{N} tracks x {V} views; median weight scale of Sigma^-1: {np.median(scale):.3g}")

# %% [markdown]
# ## 1. DLT against damped Gauss-Newton
#
# The DLT minimises an algebraic error and ignores $W$; each Gauss-Newton update moves towards the
# minimiser of the weighted reprojection error. With the default damping $\lambda = 0.1$:
#
# - $W = \Sigma^{-1}$ in normalised units (scale $\sim 2 \cdot 10^5$): the damping is negligible
#   against the normal matrix; two updates (the paper's choice) nearly reach the minimiser, three
#   reach it to machine precision;
# - the same weights at scale 1: the damping dominates the direction along the viewing ray (its
#   curvature is tiny at small baselines, section 3), so the updates correct the point sideways but
#   hardly in depth, and the error stays near the DLT's.
#
# The right panel shows the excess cost $E(P^{(k)}) / E(P^\star) - 1$ against the converged point
# (five updates at scale $2 \cdot 10^5$; the scale-1 weights share that minimiser, their cost is
# just divided by the scale). The DLT point (0 updates) comes with every result as `point_dlt`, so
# it needs no solve of its own.

# %%
iterations = [1, 2, 3, 5]  # each count compiles the solver once (~1-2 s); 0 is point_dlt
INFO, UNIT, ISO = "W = Sigma^-1 (scale ~2e5)", "W = Sigma^-1 / median (scale 1)", "W = isotropic (scale ~2e5)"
weightings = {INFO: W_info, UNIT: W_unit, ISO: W_iso}
runs = {
    name: [geo.triangulate_result(x_noisy, R, t, W, iterations=k, damping=0.1) for k in iterations]
    for name, W in weightings.items()
}
converged_cost = {
    INFO: np.asarray(runs[INFO][-1].cost),
    UNIT: np.asarray(runs[INFO][-1].cost) / np.median(scale),  # same minimiser, cost scales with W
    ISO: np.asarray(runs[ISO][-1].cost),
}

fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(11, 3.8))
for name, rs in runs.items():
    errors = [mean_error(rs[0].point_dlt)] + [mean_error(r.point) for r in rs]
    costs = [np.asarray(rs[0].dlt_cost)] + [np.asarray(r.cost) for r in rs]
    excess = [np.median(c / converged_cost[name] - 1) for c in costs]
    ax0.plot([0] + iterations, errors, marker="o", label=name)
    ax1.semilogy([0] + iterations, np.maximum(excess, 1e-16), marker="o", label=name)
ax0.set(xlabel="Gauss-Newton updates (0 = DLT)", ylabel="mean 3D error [m]", title="damping 0.1")
ax1.set(xlabel="Gauss-Newton updates (0 = DLT)", ylabel="median E / E* - 1", title="excess cost")
ax0.legend(fontsize=8)
for ax in (ax0, ax1):
    ax.grid(alpha=0.3)
plt.show()
print("mean 3D error [m] after k updates")
for name, rs in runs.items():
    print(
        f"{name:34s} 0: {mean_error(rs[0].point_dlt):.4f} ",
        "  ".join(f"{k}: {mean_error(r.point):.4f}" for k, r in zip(iterations, rs)),
    )

# %% [markdown]
# ## 2. Unrolled against implicit gradients
#
# The loss is the paper's $L_{tri}$: the mean L1 reprojection error of the triangulated point
# against the noise-free observations. Two ways to differentiate it:
#
# - **unrolled** (default): through the updates actually taken, with the fixed damping;
# - **implicit**: through the optimality condition $\nabla E(P^\star) = 0$ of the minimiser, which is
#   exact only once the updates have converged.
#
# **The scale identity.** One update depends on $W$ and $\lambda$ only through
# $(\sum J^\top W J + \lambda I)^{-1} \sum J^\top W r$, which is unchanged by $W \to cW$,
# $\lambda \to c\lambda$. Differentiating in $c$ at $c = 1$ gives, for the unrolled solver,
# $\sum_j \langle \partial L/\partial W_j, W_j\rangle = -\lambda\, \partial L/\partial\lambda$: a global
# rescaling of the weights acts exactly like changing the damping. The minimiser itself does not
# depend on a global scale of $W$, so at convergence both sides vanish, and the implicit adjoint
# (which cannot see $\lambda$ at all) gives $\sum_j \langle \partial L/\partial W_j, W_j\rangle \approx 0$.
# Below, both sides are divided by $\|\partial L/\partial W\|\,\|W\|$ to make them comparable.
# Three updates here (the paper uses two): at scale $2 \cdot 10^5$ three updates converge to machine
# precision (section 1), which makes "at convergence" exact; at scale 1 they are far from it.

# %%
sub = slice(0, 32)  # a few tracks are enough for gradients
xs, Rs, ts, xcs = x_noisy[sub], R[sub], t[sub], x_clean[sub]


def loss(W, damping, adjoint):
    P = geo.triangulate(xs, Rs, ts, W, iterations=3, damping=damping, adjoint=adjoint)
    return jnp.mean(geo.triangulation_loss(xcs, P, Rs, ts))


grad = jax.jit(jax.grad(loss, argnums=(0, 1)), static_argnums=2)
regimes = {"scale 1, 3 updates (not converged)": W_unit[sub], "scale ~2e5, 3 updates (converged)": W_info[sub]}
grads = {}
print("relative to |dL/dW| |W|:")
print(f"{'regime':36s} {'adjoint':9s} {'sum<dL/dW,W>':>14s} {'-lam dL/dlam':>14s} {'difference':>11s}")
for regime, W in regimes.items():
    for adjoint in ("unrolled", "implicit"):
        gW, glam = grad(jnp.asarray(W), jnp.asarray(0.1), adjoint)
        grads[regime, adjoint] = np.asarray(gW)
        ref = float(jnp.linalg.norm(gW) * np.linalg.norm(W))
        lhs, rhs = float(jnp.sum(gW * W)) / ref, float(-0.1 * glam) / ref
        # the implicit adjoint has no derivative in the damping (the minimiser does not depend on it)
        diff = f"{abs(lhs - rhs):11.1e}" if adjoint == "unrolled" else f"{'-':>11s}"
        print(f"{regime:36s} {adjoint:9s} {lhs:14.3e} {rhs:14.3e} {diff}")

# %% [markdown]
# Where the updates have converged, unrolled and implicit gradients with respect to every entry of
# $W$ agree; after two updates at scale 1 they do not -- the unrolled gradient carries the
# information of how the *finite* solver responds, including to the global scale.

# %%
fig, axes = plt.subplots(1, 2, figsize=(10, 4))
for ax, regime in zip(axes, regimes):
    u, i = grads[regime, "unrolled"].ravel(), grads[regime, "implicit"].ravel()
    lim = 1.05 * max(np.abs(u).max(), np.abs(i).max())
    ax.plot([-lim, lim], [-lim, lim], color="grey", linewidth=0.8)
    ax.scatter(i, u, s=6)
    ax.set(xlim=(-lim, lim), ylim=(-lim, lim), xlabel="implicit dL/dW", ylabel="unrolled dL/dW", title=regime)
    ax.ticklabel_format(style="sci", scilimits=(-2, 2))
    ax.grid(alpha=0.3)
plt.show()

# %% [markdown]
# ## 3. Damping and the learnability of the global scale
#
# With a fixed $\lambda$ and two updates, the triangulated point depends on the global scale $c$ of
# the weights, and by the identity above only through $c / \lambda$: sweeping $c$ at
# $\lambda = 0.1$ and sweeping $\lambda$ at $c = 1$ trace the same curve. Small $c/\lambda$: the
# updates barely move the DLT point. Large $c/\lambda$: converged, the scale is invisible again.
# In between the loss changes with $c$, so a network predicting $W$ can learn its scale from the
# triangulation loss -- and can *reject* an observation by predicting a small scale for it.
# Note the two ranges: the reprojection loss already responds to $c$ around the KLTNet-like
# operating point $c/\lambda = 10$ (sideways corrections), the 3D error only from
# $c/\lambda \sim 10^3$ on (depth); the next cell shows why.

# %%
cs = np.logspace(-3, 6, 19)
lams = 0.1 / np.logspace(-3, 6, 10)
sweep_c = [geo.triangulate(x_noisy, R, t, c * W_unit, iterations=2, damping=0.1) for c in cs]
sweep_lam = [geo.triangulate(x_noisy, R, t, W_unit, iterations=2, damping=lam) for lam in lams]


def loss_all(P):
    return float(jnp.mean(geo.triangulation_loss(x_clean, P, R, t))) * F  # in pixels


fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(11, 3.8))
ax0.semilogx(cs / 0.1, [mean_error(P) for P in sweep_c], marker="o", label="scale c swept, damping 0.1")
ax0.semilogx(
    1 / lams,
    [mean_error(P) for P in sweep_lam],
    marker="x",
    linestyle="none",
    markersize=9,
    label="damping swept, c = 1",
)
ax1.semilogx(cs / 0.1, [loss_all(P) for P in sweep_c], marker="o")
for ax, what in ((ax0, "mean 3D error [m]"), (ax1, "L_tri x F [px]")):
    ax.axvline(1 / 0.1, color="grey", linestyle=":", label="KLTNet-like weights (c = 1, damping 0.1)")
    ax.set(xlabel="c / damping", ylabel=what, title="2 updates")
    ax.grid(alpha=0.3)
ax0.legend(fontsize=8)
plt.show()

# %% [markdown]
# **Why the depth direction.** The eigenvalues of the undamped normal matrix
# $\sum_j J_j^\top W_j J_j$ (reported by `triangulate_result(...).normal_eigenvalues`) are two
# sideways directions of order $\sum_j 1/z_j^2$ and one along the viewing ray that shrinks with the
# square of baseline / depth. One damped update scales the Gauss-Newton step along eigen-direction
# $i$ by $\mu_i / (\mu_i + \lambda)$: the sideways error is corrected for any reasonable damping, the
# depth error only once $\mu_{\min}$ (times the weights' scale) is comparable to $\lambda$.

# %%
baselines = [0.05, 0.1, 0.2, 0.5, 1.0, 2.0]
eig = []
for b in baselines:
    Pb, Rb, tb, xb = make_scene(np.random.default_rng(1), baseline=b)
    eig.append(np.median(np.asarray(geo.triangulate_result(xb, Rb, tb, iterations=2).normal_eigenvalues), axis=0))
eig = np.array(eig)  # (baselines, 3), ascending; W = I
mu = np.median(np.asarray(geo.triangulate_result(x_clean, R, t, iterations=2).normal_eigenvalues), axis=0)

fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(11, 3.8))
for i, name in enumerate(["depth (smallest)", "sideways", "sideways"]):
    ax0.loglog(baselines, eig[:, i], marker="o", label=name if i < 2 else None, color=f"C{min(i, 1)}")
ax0.axhline(0.1, color="grey", linestyle=":", label="damping 0.1")
ax0.set(xlabel="baseline [m]", ylabel="eigenvalue of sum J^T J", title="W = I, depth 3-6 m")
ax0.legend(fontsize=8)
damp = np.logspace(-7, 1, 100)
for i, name in enumerate(["depth", "sideways", "sideways"]):
    ax1.semilogx(damp, mu[i] / (mu[i] + damp), label=name if i < 2 else None, color=f"C{min(i, 1)}")
ax1.axvline(0.1, color="grey", linestyle=":", label="damping 0.1")
ax1.set(xlabel="damping", ylabel="mu / (mu + damping)", title="share of the GN step taken (0.5 m baseline)")
ax1.legend(fontsize=8)
for ax in (ax0, ax1):
    ax.grid(alpha=0.3)
plt.show()
print("median eigenvalues at 0.5 m baseline:", np.array2string(mu, formatter={"float_kind": "{:.2e}".format}))

# %% [markdown]
# ## 4. Anisotropic weights against anisotropic noise
#
# The noise here is strongly anisotropic (3 px against 0.5 px). Weighting each residual by the
# inverse covariance, rather than by an isotropic weight of the same scale, should lower the 3D
# error -- which is why KLTNet predicts a full $2\times2$ $W$ (scale, angle, anisotropy) rather than
# a scalar. Converged solves (five updates at scale $\sim 2 \cdot 10^5$), plus what the paper's two
# updates give with the same weights at scale 1. (The isotropic weight is no better than the DLT
# here: with noise this anisotropic, its minimiser is simply not the maximum-likelihood point.)

# %%
final = {
    "DLT": runs[INFO][0].point_dlt,
    "isotropic W": runs[ISO][-1].point,
    "W = Sigma^-1": runs[INFO][-1].point,
    "Sigma^-1/median, 2 upd.": runs[UNIT][iterations.index(2)].point,
}
table = {name: mean_error(P) for name, P in final.items()}
err_iso = np.linalg.norm(np.asarray(final["isotropic W"]) - P_true, axis=-1)
err_aniso = np.linalg.norm(np.asarray(final["W = Sigma^-1"]) - P_true, axis=-1)
print({k: round(v, 4) for k, v in table.items()})
print(f"Sigma^-1 beats the isotropic weight on {np.mean(err_aniso < err_iso):.0%} of the tracks")
ablation_bars_figure(table, "mean 3D error [m]", title="anisotropic pixel noise (3 px / 0.5 px)")

# %%
print(f"notebook ran in {time.perf_counter() - t_start:.1f} s")
