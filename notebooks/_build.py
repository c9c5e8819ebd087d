"""Write the notebooks of this folder from their cell sources (stored without outputs).

    python notebooks/_build.py            # all notebooks built here
    python notebooks/_build.py 01         # those whose file name starts with "01"

Notebooks are generated so that their diffs stay readable (cell ids are fixed, not random) and
so that no output is ever committed; ``tests/test_notebooks.py`` executes every ``*.ipynb`` here.
A notebook may also be kept by hand -- the test does not care how it was made.
"""

from __future__ import annotations

import sys
from pathlib import Path

import nbformat
from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook

HERE = Path(__file__).resolve().parent


def md(source: str) -> tuple[str, str]:
    return ("markdown", source.strip("\n"))


def code(source: str) -> tuple[str, str]:
    return ("code", source.strip("\n"))


# ---------------------------------------------------------------------------------------------
# 01: differentiable triangulation

NB01 = [
    md(r"""
# Differentiable triangulation: DLT, damped Gauss-Newton, and what the weights' scale does

`kltnet_jax.geometry.triangulate` is the layer that supervises KLTNet's confidence weights: a DLT
initialisation followed by a fixed number of damped Gauss-Newton updates of

$$E(P) = \sum_j (x_j - \Pi_j(P))^\top W_j\, (x_j - \Pi_j(P)),\qquad
P \leftarrow P + \Big(\sum_j J_j^\top W_j J_j + \lambda I\Big)^{-1} \sum_j J_j^\top W_j\,(x_j - \Pi_j(P)).$$

This notebook looks at four things on synthetic tracks:

1. DLT against damped Gauss-Newton: error against the number of updates;
2. unrolled against implicit gradients, and the *scale identity*
   $\sum_j \langle \partial L/\partial W_j, W_j\rangle = -\lambda\, \partial L/\partial\lambda$;
3. what the damping does to the learnability of the weights' global scale (the small-baseline
   depth direction);
4. anisotropic weights against anisotropic noise.

Conventions (DESIGN.md): `x` are normalised image coordinates $K^{-1}[u, v, 1]$, poses are
world-to-camera $(R_j, t_j)$ with $X_c = R_j P + t_j$. Runs in well under a minute on a CPU; most
of that is compiling the solver for each iteration count.
"""),
    code(r"""
%matplotlib inline
import time

import jax

jax.config.update("jax_enable_x64", True)  # float64: the scale identity below then holds to rounding error
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

from kltnet_jax import geometry as geo
from kltnet_jax.viz import ablation_bars_figure

t_start = time.perf_counter()
"""),
    md(r"""
## A synthetic scene

Points 3-6 m in front of a row of six cameras spread over a 0.5 m baseline (small random
rotations), focal length $F = 300$ px. Pixel noise is anisotropic: standard deviations of 3 px and
0.5 px along a random direction per observation, covariance $\Sigma_j$ (pixels). In normalised
coordinates the covariance is $\Sigma_j / F^2$, so the statistically right weight is
$W_j = F^2 \Sigma_j^{-1}$, with a scale ($\operatorname{tr} W / 2$) around $2 \cdot 10^5$.
KLTNet's weights are dimensionless and divided by their training-set median scale, so they live
near scale 1: `W_unit` below is $\Sigma^{-1}$ with that normalisation. The two differ *only* by a
global factor, so they have the same minimiser.
"""),
    code(r"""
F = 300.0  # pixels per normalised unit


def make_scene(rng, n_tracks=300, n_views=6, baseline=0.5, depth=(3.0, 6.0)):
    # Same cameras for every track, broadcast so each track is an independent problem.
    P = np.column_stack([
        rng.uniform(-1.0, 1.0, n_tracks), rng.uniform(-0.7, 0.7, n_tracks), rng.uniform(*depth, n_tracks),
    ])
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

W_info = F**2 * np.linalg.inv(Sigma_px)          # inverse covariance in normalised units
scale = np.trace(W_info, axis1=-2, axis2=-1) / 2  # s of W = s R diag(beta, 1 - beta) R^T
W_unit = W_info / np.median(scale)               # KLTNet-like: median scale 1
W_iso = np.mean(scale) * np.broadcast_to(np.eye(2), (N, V, 2, 2))  # isotropic, same scale


def mean_error(P):
    return float(np.mean(np.linalg.norm(np.asarray(P) - P_true, axis=-1)))


print(f"{N} tracks x {V} views; median weight scale of Sigma^-1: {np.median(scale):.3g}")
"""),
    md(r"""
## 1. DLT against damped Gauss-Newton

The DLT minimises an algebraic error and ignores $W$; each Gauss-Newton update moves towards the
minimiser of the weighted reprojection error. With the default damping $\lambda = 0.1$:

- $W = \Sigma^{-1}$ in normalised units (scale $\sim 2 \cdot 10^5$): the damping is negligible
  against the normal matrix; two updates (the paper's choice) nearly reach the minimiser, three
  reach it to machine precision;
- the same weights at scale 1: the damping dominates the direction along the viewing ray (its
  curvature is tiny at small baselines, section 3), so the updates correct the point sideways but
  hardly in depth, and the error stays near the DLT's.

The right panel shows the excess cost $E(P^{(k)}) / E(P^\star) - 1$ against the converged point
(five updates at scale $2 \cdot 10^5$; the scale-1 weights share that minimiser, their cost is
just divided by the scale). The DLT point (0 updates) comes with every result as `point_dlt`, so
it needs no solve of its own.
"""),
    code(r"""
iterations = [1, 2, 3, 5]  # each count compiles the solver once (~1-2 s); 0 is point_dlt
INFO, UNIT, ISO = "W = Sigma^-1 (scale ~2e5)", "W = Sigma^-1 / median (scale 1)", "W = isotropic (scale ~2e5)"
weightings = {INFO: W_info, UNIT: W_unit, ISO: W_iso}
runs = {name: [geo.triangulate_result(x_noisy, R, t, W, iterations=k, damping=0.1) for k in iterations]
        for name, W in weightings.items()}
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
    print(f"{name:34s} 0: {mean_error(rs[0].point_dlt):.4f} ",
          "  ".join(f"{k}: {mean_error(r.point):.4f}" for k, r in zip(iterations, rs)))
"""),
    md(r"""
## 2. Unrolled against implicit gradients

The loss is the paper's $L_{tri}$: the mean L1 reprojection error of the triangulated point
against the noise-free observations. Two ways to differentiate it:

- **unrolled** (default): through the updates actually taken, with the fixed damping;
- **implicit**: through the optimality condition $\nabla E(P^\star) = 0$ of the minimiser, which is
  exact only once the updates have converged.

**The scale identity.** One update depends on $W$ and $\lambda$ only through
$(\sum J^\top W J + \lambda I)^{-1} \sum J^\top W r$, which is unchanged by $W \to cW$,
$\lambda \to c\lambda$. Differentiating in $c$ at $c = 1$ gives, for the unrolled solver,
$\sum_j \langle \partial L/\partial W_j, W_j\rangle = -\lambda\, \partial L/\partial\lambda$: a global
rescaling of the weights acts exactly like changing the damping. The minimiser itself does not
depend on a global scale of $W$, so at convergence both sides vanish, and the implicit adjoint
(which cannot see $\lambda$ at all) gives $\sum_j \langle \partial L/\partial W_j, W_j\rangle \approx 0$.
Below, both sides are divided by $\|\partial L/\partial W\|\,\|W\|$ to make them comparable.
Three updates here (the paper uses two): at scale $2 \cdot 10^5$ three updates converge to machine
precision (section 1), which makes "at convergence" exact; at scale 1 they are far from it.
"""),
    code(r"""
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
"""),
    md(r"""
Where the updates have converged, unrolled and implicit gradients with respect to every entry of
$W$ agree; after two updates at scale 1 they do not -- the unrolled gradient carries the
information of how the *finite* solver responds, including to the global scale.
"""),
    code(r"""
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
"""),
    md(r"""
## 3. Damping and the learnability of the global scale

With a fixed $\lambda$ and two updates, the triangulated point depends on the global scale $c$ of
the weights, and by the identity above only through $c / \lambda$: sweeping $c$ at
$\lambda = 0.1$ and sweeping $\lambda$ at $c = 1$ trace the same curve. Small $c/\lambda$: the
updates barely move the DLT point. Large $c/\lambda$: converged, the scale is invisible again.
In between the loss changes with $c$, so a network predicting $W$ can learn its scale from the
triangulation loss -- and can *reject* an observation by predicting a small scale for it.
Note the two ranges: the reprojection loss already responds to $c$ around the KLTNet-like
operating point $c/\lambda = 10$ (sideways corrections), the 3D error only from
$c/\lambda \sim 10^3$ on (depth); the next cell shows why.
"""),
    code(r"""
cs = np.logspace(-3, 6, 19)
lams = 0.1 / np.logspace(-3, 6, 10)
sweep_c = [geo.triangulate(x_noisy, R, t, c * W_unit, iterations=2, damping=0.1) for c in cs]
sweep_lam = [geo.triangulate(x_noisy, R, t, W_unit, iterations=2, damping=lam) for lam in lams]
loss_all = lambda P: float(jnp.mean(geo.triangulation_loss(x_clean, P, R, t))) * F  # in pixels

fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(11, 3.8))
ax0.semilogx(cs / 0.1, [mean_error(P) for P in sweep_c], marker="o", label="scale c swept, damping 0.1")
ax0.semilogx(1 / lams, [mean_error(P) for P in sweep_lam], marker="x", linestyle="none", markersize=9,
             label="damping swept, c = 1")
ax1.semilogx(cs / 0.1, [loss_all(P) for P in sweep_c], marker="o")
for ax, what in ((ax0, "mean 3D error [m]"), (ax1, "L_tri x F [px]")):
    ax.axvline(1 / 0.1, color="grey", linestyle=":", label="KLTNet-like weights (c = 1, damping 0.1)")
    ax.set(xlabel="c / damping", ylabel=what, title="2 updates")
    ax.grid(alpha=0.3)
ax0.legend(fontsize=8)
plt.show()
"""),
    md(r"""
**Why the depth direction.** The eigenvalues of the undamped normal matrix
$\sum_j J_j^\top W_j J_j$ (reported by `triangulate_result(...).normal_eigenvalues`) are two
sideways directions of order $\sum_j 1/z_j^2$ and one along the viewing ray that shrinks with the
square of baseline / depth. One damped update scales the Gauss-Newton step along eigen-direction
$i$ by $\mu_i / (\mu_i + \lambda)$: the sideways error is corrected for any reasonable damping, the
depth error only once $\mu_{\min}$ (times the weights' scale) is comparable to $\lambda$.
"""),
    code(r"""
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
"""),
    md(r"""
## 4. Anisotropic weights against anisotropic noise

The noise here is strongly anisotropic (3 px against 0.5 px). Weighting each residual by the
inverse covariance, rather than by an isotropic weight of the same scale, should lower the 3D
error -- which is why KLTNet predicts a full $2\times2$ $W$ (scale, angle, anisotropy) rather than
a scalar. Converged solves (five updates at scale $\sim 2 \cdot 10^5$), plus what the paper's two
updates give with the same weights at scale 1. (The isotropic weight is no better than the DLT
here: with noise this anisotropic, its minimiser is simply not the maximum-likelihood point.)
"""),
    code(r"""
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
"""),
    code(r"""
print(f"notebook ran in {time.perf_counter() - t_start:.1f} s")
"""),
]

# ---------------------------------------------------------------------------------------------
# 02: tracking a held-out sequence with KLTNet and OpenCV KLT

NB02 = [
    md(r"""
# Tracking: KLTNet against OpenCV KLT, the errors, and the weights

One short held-out sequence from `data_gen` (the `eval` preset: evaluation texture pool, the
handheld-like camera of the evaluation protocol), its frame-0 GFTT features tracked

- with **KLTNet** (`Tracker.pretrained()`: the shipped CoarseFlowNet and the anisotropic,
  triangulation-supervised TriPatchRefiner, `kltnet_jax/weights/`), and
- with **OpenCV KLT** (pyramidal Lucas-Kanade with VINS-Mono's settings),

scored against the exact ground truth (`kltnet_jax.eval.metrics`: tracks visible in every frame are
evaluated, frame 0 is the detection and not scored, a lost track is a miss from then on). Then the
confidence weights: what they look like on the image, and whether they say anything about the
error. Runs in about a minute on a 2-core CPU (rendering the sequence and compiling the tracker
take most of it).
"""),
    code(r"""
%matplotlib inline
import dataclasses
import time

import matplotlib.pyplot as plt
import numpy as np
from IPython.display import Markdown, display

import data_gen as dg
from kltnet_jax import Tracker
from kltnet_jax.eval import baselines, metrics
from kltnet_jax.viz import precision_curve_figure, temporal_boxplot_figure, track_colors, weight_ellipses

t_start = time.perf_counter()
"""),
    md(r"""
## A held-out sequence

30 frames at 320x240. The ground-truth tracks come from the rendered depth and poses. Two settings
of the GT features differ from the preset's defaults, both because the frames are small and few:
GFTT's minimum distance is 10 px (VINS-Mono's 30 px is meant for 640x480 and leaves a handful of
features here), and no minimum parallax is required (that filter exists for triangulation
supervision; 30 frames of a slow handheld camera have little parallax, and tracking does not need
any).
"""),
    code(r"""
cfg = dg.preset("eval", frames=30, width=320, height=240)
seq = dg.generate_sequence(cfg.sequence, seed=5)
gt = dg.compute_tracks(seq, dataclasses.replace(cfg.tracks, min_distance=10.0, min_parallax=0.0))
evaluated = metrics.evaluated_tracks(gt.visible)
T, P = gt.visible.shape
print(f"{T} frames {seq.frames.shape[2]}x{seq.frames.shape[1]}, {P} features in frame 0, "
      f"{evaluated.sum()} visible in every frame (evaluated); rendered in {time.perf_counter() - t_start:.0f} s")
"""),
    md(r"""
## Tracking

The offline tracker runs CoarseFlowNet over consecutive frame pairs and the refiner's recurrence as
one compiled `lax.scan`; the first call compiles it for this sequence length, the second is timed.
Both trackers start from the GT frame-0 positions.
"""),
    code(r"""
tracker = Tracker.pretrained()
t0 = time.perf_counter()
res = tracker.track(seq.frames, gt.tracks[0])
t_first = time.perf_counter() - t0
t0 = time.perf_counter()
res = tracker.track(seq.frames, gt.tracks[0])
ms_net = 1e3 * (time.perf_counter() - t0) / (T - 1)
t0 = time.perf_counter()
klt = baselines.klt_track(seq.frames, gt.tracks[0])
ms_klt = 1e3 * (time.perf_counter() - t0) / (T - 1)
print(f"KLTNet: first call (compiles) {t_first:.1f} s, then {ms_net:.1f} ms/frame; OpenCV KLT {ms_klt:.1f} ms/frame")
"""),
    md(r"""
## Metrics

Precision is the share of scored observations within 1/2/3/5 px; *median first/last* is the
median error over the first/last fifth of the frames (the paper's short and long intervals);
survival is the share of evaluated tracks still alive at the last frame. ms/frame is measured on
whatever this machine is doing besides (the tracker benchmark, `kltnet bench tracker`, is the
place for timings).
"""),
    code(r"""
methods = {"KLTNet": res, "OpenCV KLT": klt}
ms = {"KLTNet": ms_net, "OpenCV KLT": ms_klt}
summary = {name: metrics.summarize(r.tracks, r.valid, gt.tracks, gt.visible) for name, r in methods.items()}
errors = {name: metrics.tracking_errors(r.tracks, r.valid, gt.tracks, gt.visible) for name, r in methods.items()}

cols = [("prec@1px", "< 1 px"), ("prec@2px", "< 2 px"), ("prec@3px", "< 3 px"), ("prec@5px", "< 5 px"),
        ("ap_tapvid", "AP (TAP-Vid)"), ("median_first", "median first [px]"), ("median_last", "median last [px]"),
        ("survival_final", "survival")]
lines = ["| method | " + " | ".join(c[1] for c in cols) + " | ms/frame |", "|---" * (len(cols) + 2) + "|"]
for name, s in summary.items():
    vals = [f"{100 * s[k]:.1f}%" if k.startswith("prec") or k == "survival_final" else f"{s[k]:.3f}" for k, _ in cols]
    lines.append(f"| {name} | " + " | ".join(vals) + f" | {ms[name]:.1f} |")
display(Markdown("\n".join(lines) + f"\n\n{summary['KLTNet']['n_tracks']} tracks, {summary['KLTNet']['n_obs']} scored observations each."))
"""),
    code(r"""
curves = {name: metrics.precision_curve(e) for name, e in errors.items()}
display(precision_curve_figure(curves, title=f"Tracking precision ({T} held-out frames)"))
display(temporal_boxplot_figure(errors, title="Tracking error per interval"))
# the axis reaches the largest finite error (a track that drifted off); the same boxes, zoomed in
finite = np.concatenate([e[np.isfinite(e)] for e in errors.values()])
zoom_top = 1.5 * np.quantile(finite, 0.9)
if finite.max() > 3 * zoom_top:
    zoom = temporal_boxplot_figure(errors, title="the same, zoomed to the boxes")
    zoom.axes[0].set_ylim(0.0, zoom_top)
    for text in zoom.axes[0].texts:  # the "% lost" labels sit at the top of the full axis
        text.set_visible(False)
    display(zoom)
temporal = {name: metrics.temporal_errors(e) for name, e in errors.items()}
for name, te in temporal.items():
    print(f"{name:11s} median per interval [px]:", "  ".join(f"{m:.2f}" for m in te["median"]),
          "| lost:", "  ".join(f"{100 * s:.0f}%" for s in te["lost_share"]))
"""),
    md(r"""
## Tracks and weights on the image

The last frame with each evaluated KLTNet track's path (coloured by track), its final position
(dot), the ground truth (white cross), and its confidence weight $W$ drawn as the ellipse
$\{r : r^\top W r = 1\}$ (`kltnet_jax.viz.weight_ellipses`, as in the rerun recordings): $W$ weighs
residuals in normalised image coordinates and is divided by the training-set median scale, so
the ellipse is mapped to pixels with a fixed factor (`scale_px`: a median-scale isotropic $W$ draws
a circle of that radius). A small ellipse is a confident observation; its long axis is the
direction the tracker is least sure about.
"""),
    code(r"""
t_show = T - 1
alive = np.cumprod(res.valid, axis=0).astype(bool)
ids = np.flatnonzero(evaluated)
colors = track_colors(ids) / 255.0
scale_px = 6.0
ellipses = weight_ellipses(res.tracks[t_show, ids], res.weights[t_show, ids], K=seq.K, scale_px=scale_px)

fig, ax = plt.subplots(figsize=(9, 6.75))
ax.imshow(seq.frames[t_show])
for k, p in enumerate(ids):
    ok = alive[:, p]
    ax.plot(res.tracks[ok, p, 0], res.tracks[ok, p, 1], color=colors[k], linewidth=1)
    if ok[t_show]:
        ax.plot(*ellipses[k].T, color=colors[k], linewidth=1.2)
        ax.scatter(*res.tracks[t_show, p], color=colors[k], s=12, zorder=3)
ax.scatter(gt.tracks[t_show, ids, 0], gt.tracks[t_show, ids, 1], marker="x", color="white", s=20, linewidths=1, zorder=4)
ax.set_title(f"frame {t_show}: KLTNet tracks, W ellipses (scale_px = {scale_px:g}), GT as white crosses")
ax.set_axis_off()
plt.show()
"""),
    md(r"""
## Do the weights know the error?

Each KLTNet observation's weight is $W = s\, R_\alpha \operatorname{diag}(\beta, 1-\beta) R_\alpha^\top$
with normalised scale $s = \operatorname{tr} W$ (median 1 on the training set). If the weights are
informative, observations with a small $s$ should have larger errors: below, the scale against the
pixel error of every live observation of frames 1.., with the median error per scale quintile, and
Spearman's rank correlation (negative = larger weight, smaller error). The right panel checks the
anisotropy: the error's component along $W$'s weak eigenvector (the ellipse's long axis) against
its component along the strong one; for an informative $W$ the first is the larger.
"""),
    code(r"""
obs = alive[1:, evaluated]                       # live observations of the evaluated tracks, frames 1..
W = res.weights[1:, evaluated][obs]              # (n, 2, 2)
e_vec = (res.tracks[1:, evaluated] - gt.tracks[1:, evaluated])[obs]
err = np.linalg.norm(e_vec, axis=-1)
s = np.trace(W, axis1=-2, axis2=-1)


def ranks(a):
    # ranks with ties averaged (what Spearman's rho needs; scipy is not a dependency)
    r = np.empty(len(a))
    r[np.argsort(a, kind="stable")] = np.arange(len(a))
    _, inv = np.unique(a, return_inverse=True)
    return (np.bincount(inv, r) / np.bincount(inv))[inv]


def spearman(a, b):
    ra, rb = ranks(a), ranks(b)
    return float(np.corrcoef(ra, rb)[0, 1]) if ra.std() > 0 and rb.std() > 0 else float("nan")


lam, vec = np.linalg.eigh(0.5 * (W + np.swapaxes(W, -1, -2)))  # ascending: vec[..., 0] is the weak direction
along_weak = np.abs(np.einsum("ni,ni->n", e_vec, vec[..., 0]))
along_strong = np.abs(np.einsum("ni,ni->n", e_vec, vec[..., 1]))
anisotropy = lam[:, 1] / np.maximum(lam[:, 0], 1e-12)

fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(11, 4))
ax0.scatter(s, np.maximum(err, 1e-3), s=6, alpha=0.5)
edges = np.quantile(s, np.linspace(0, 1, 6))
centres, medians = [], []
for lo, hi in zip(edges[:-1], edges[1:]):
    m = (s >= lo) & (s <= hi)
    if m.any():
        centres.append(np.median(s[m])), medians.append(np.median(err[m]))
ax0.plot(centres, np.maximum(medians, 1e-3), color="C3", marker="o", label="median per scale quintile")
ax0.set(xscale="log", yscale="log", xlabel="normalised scale s = tr W", ylabel="tracking error [px]",
        title=f"Spearman rho = {spearman(s, err):+.2f} ({len(err)} observations)")
ax0.legend(fontsize=8)
lim = max(along_weak.max(), along_strong.max(), 1e-2) * 1.1
ax1.scatter(np.maximum(along_strong, 1e-4), np.maximum(along_weak, 1e-4), c=np.log10(anisotropy), s=6, cmap="viridis")
ax1.plot([1e-4, lim], [1e-4, lim], color="grey", linewidth=0.8)
ax1.set(xscale="log", yscale="log", xlabel="|error| along W's strong axis [px]", ylabel="|error| along W's weak axis [px]",
        title="colour: log10 anisotropy (eigenvalue ratio)")
for ax in (ax0, ax1):
    ax.grid(alpha=0.3)
plt.show()
print(f"median scale {np.median(s):.3g} (quartiles {np.quantile(s, 0.25):.3g}-{np.quantile(s, 0.75):.3g}); "
      f"median eigenvalue ratio {np.median(anisotropy):.2f}")
print(f"median |error| along weak axis {np.median(along_weak):.3f} px, along strong axis {np.median(along_strong):.3f} px; "
      f"weak > strong for {np.mean(along_weak > along_strong):.0%} of the observations")
"""),
    code(r"""
print(f"notebook ran in {time.perf_counter() - t_start:.1f} s")
"""),
]

# ---------------------------------------------------------------------------------------------
# 03: comparing the weight-supervision strategies of an experiment run

NB03 = [
    md(r"""
# Weight supervision: what the strategies R1-R6 do

The paper's main ablation (Table III) trains the same TriPatchRefiner with different supervision of
its confidence weights $W$ and compares them with the coarse flow alone and with OpenCV KLT:

| row | W | supervised by |
|---|---|---|
| R1 | I | CoarseFlowNet only (no refiner) |
| R2 | I | offset loss only (`fixed`) |
| R3 / R4 | $sI$ / $W(s, \alpha, \beta)$ | Gaussian NLL of the GT position, pixels (`nll_iso` / `nll_aniso`) |
| R5 / R6 | $sI$ / $W(s, \alpha, \beta)$ | differentiable triangulation, normalised coordinates (`tri_iso` / `tri_aniso`, KLTNet) |
| KLT | I | OpenCV pyramidal LK (VINS-Mono settings) |

This notebook reads an **experiment run directory** written by `python -m experiments.run`
(`experiments/README.md`): the per-row metrics in `rows/<row>.json`, the per-observation errors in
`rows/<row>_errors.npy`, and, for the weights themselves, the trained refiners under `train/` and
the held-out data the run evaluated on. Which run:

1. the directory named by the environment variable `KLTNET_RUN_DIR`, else
2. `experiments/results/smoke/` in the repository if it holds a finished run, else
3. the `smoke` preset run here into a temporary directory, removed at the end (2-3 minutes on 2
   cores: it renders a tiny dataset and trains each refiner for 2 steps from a *random*
   CoarseFlowNet -- it exercises the pipeline, its numbers mean nothing). To keep such a run, set
   `KLTNET_RUN_DIR` to an empty or new directory: the smoke preset is then run into it.

For real numbers point `KLTNET_RUN_DIR` at a `cpu` or `paper` preset run.
"""),
    code(r"""
%matplotlib inline
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
from IPython.display import Markdown, display

t_start = time.perf_counter()
# the experiments package lives in the repository (it is not installed): find the root from here
ROOT = next(p for p in [Path.cwd(), *Path.cwd().parents] if (p / "experiments" / "run.py").exists())
sys.path.insert(0, str(ROOT))

from experiments.configs import TABLES, make_experiment  # noqa: E402
from experiments.report import COLUMNS  # noqa: E402
from experiments.run import run_experiment  # noqa: E402
from kltnet_jax.eval import metrics  # noqa: E402
from kltnet_jax.viz import precision_curve_figure, temporal_boxplot_figure  # noqa: E402

COMMITTED = ROOT / "experiments" / "results" / "smoke"
if os.environ.get("KLTNET_RUN_DIR"):
    # a directory without a run in it gets the smoke preset, and keeps it
    RUN_DIR = Path(os.environ["KLTNET_RUN_DIR"]).expanduser().resolve()
    RUN_SMOKE, KEEP = not (RUN_DIR / "config.json").exists(), True
elif (COMMITTED / "config.json").exists() and (COMMITTED / "rows").is_dir():
    RUN_DIR, RUN_SMOKE, KEEP = COMMITTED, False, True
else:  # a scratch run, removed at the end of the notebook
    RUN_DIR, RUN_SMOKE, KEEP = Path(tempfile.mkdtemp(prefix="kltnet_smoke_")), True, False
print(f"run directory: {RUN_DIR}" + ("  (running the smoke preset into it)" if RUN_SMOKE else ""))
"""),
    md(r"""
## Running the smoke preset (only when no run directory was given)

In two parts, each well inside a notebook cell's time limit: first data generation, the random
CoarseFlowNet, the rows without training (R1, KLT) and R2-R3, then R4-R6. Rows already finished in
the directory are skipped (`run_experiment` resumes), so rerunning these cells is cheap.
"""),
    code(r"""
if RUN_SMOKE:
    SMOKE = make_experiment("smoke", RUN_DIR)
    run_experiment(SMOKE, RUN_DIR, only=("R1", "KLT", "R2", "R3"))
"""),
    code(r"""
if RUN_SMOKE:
    run_experiment(SMOKE, RUN_DIR, only=("R4", "R5", "R6"))
"""),
    md(r"""
## The run

Rows are read straight from `rows/*.json` (what `tables.md` is made from).
"""),
    code(r"""
CONFIG = json.loads((RUN_DIR / "config.json").read_text())
results, errors = {}, {}
for path in sorted((RUN_DIR / "rows").glob("*.json")):
    r = json.loads(path.read_text())
    results[r["row"]] = r
    epath = path.with_name(f"{r['row']}_errors.npy")
    if epath.exists():
        errors[r["row"]] = np.load(epath)
ORDER = [n for n in ("R1", "R2", "R3", "R4", "R5", "R6", "KLT", "KLT-FB", "DIS") if n in results]
ORDER += [n for n in results if n not in ORDER]
failed = sorted(p.name.split(".")[0] for p in (RUN_DIR / "rows").glob("*.error.txt"))
any_row = results[ORDER[0]]
print(f"preset {CONFIG['preset']!r}: {len(results)} rows ({', '.join(ORDER)})"
      + (f"; FAILED: {failed}" if failed else ""))
print(f"evaluated on {len(any_row['eval_sequences'])} held-out sequence(s) x {any_row['eval_frames']} frames, "
      f"{any_row['tracking']['n_tracks']} tracks, {any_row['tracking']['n_obs']} scored observations per row")
"""),
    md(r"""
## The main table

Tracking: the share of scored observations within 1/2/3/5 px, TAP-Vid's average precision, the
median error over the first (*short*) and last (*long*) fifth of the frames, and the share of
tracks alive at the end. Best value of each column in bold.
"""),
    code(r"""
def value(r, section, key):
    return r.get(section, {}).get(key, float("nan"))


def fmt(v, f):
    if isinstance(v, float) and not np.isfinite(v):
        return "n/a" if np.isnan(v) else "inf"
    return f.format(v)


def table(names, columns, higher_better=()):
    # markdown table; the best finite value of each column (lower, or higher for higher_better) in bold
    head = ["row", "label"] + [c[0] for c in columns]
    lines = ["| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
    cols = [[value(results[n], s, k) for n in names] for _, s, k, _ in columns]
    best = []
    for (name, _, _, _), vals in zip(columns, cols):
        v = np.array([x if isinstance(x, (int, float)) else np.nan for x in vals], float)
        ok = np.isfinite(v)
        if not ok.any() or name in ("tracks", "PnP frames") or np.ptp(v[ok]) == 0:
            best.append(None)
        else:
            best.append(np.nanmax(v[ok]) if name in higher_better else np.nanmin(v[ok]))
    for i, n in enumerate(names):
        cells = []
        for (_, _, _, f), vals, b in zip(columns, cols, best):
            text = fmt(vals[i], f)
            cells.append(f"**{text}**" if b is not None and vals[i] == b else text)
        lines.append("| " + " | ".join([n, results[n]["label"]] + cells) + " |")
    return Markdown("\n".join(lines))


TRACKING = [c for c in COLUMNS if c[1] == "tracking"]
HIGHER = {"prec@1px", "prec@2px", "prec@3px", "prec@5px", "AP (TAP-Vid)", "survival"}
main_rows = [n for n in (*TABLES["main"], "KLT") if n in results]
display(table(main_rows, TRACKING, HIGHER))
"""),
    md(r"""
The estimator proxy (`kltnet_jax.eval.proxy`) asks what the weights are for: each evaluated track
is triangulated from its live observations with GT poses (median 3-D error relative to the
point's distance), and each frame's pose is estimated by PnP from GT 3-D points (median rotation
error, degrees), once with $W = I$, once with the tracker's $W$, and once with $W$ after rejecting
observations whose scale is below a quarter of the sequence's median. For rows without weights
(R1, R2, KLT) the three coincide.
"""),
    code(r"""
PROXY = [c for c in COLUMNS if c[1] in ("triangulation", "pnp") and not c[0].startswith("PnP trans")]
display(table(main_rows, PROXY))
others = {t: [n for n in names if n in results] for t, names in TABLES.items() if t != "main"}
for t, names in others.items():
    if len(names) > 1 and any(n not in main_rows for n in names):  # tables with rows beyond the main one
        display(Markdown(f"**{t}**"))
        display(table(names, [c for c in COLUMNS if c[0] in ("prec@1px", "prec@3px", "median short [px]", "median long [px]",
                                                             "tri rel err, W", "PnP rot [deg], W")], HIGHER))
"""),
    md(r"""
## Precision curves and errors over time
"""),
    code(r"""
curves = {n: results[n]["tracking"]["precision_curve"] for n in main_rows}
display(precision_curve_figure(curves, title="Tracking precision (held-out)", figsize=(6.5, 4.0)))
box_rows = [n for n in ("KLT", "R1", "R2", "R4", "R6") if n in errors]
display(temporal_boxplot_figure({n: errors[n] for n in box_rows}, title="Tracking error per interval", figsize=(8.0, 3.8)))
"""),
    md(r"""
## Estimator proxy: predicted W against W = I

The bars are the proxy errors of each row with $W = I$, with its predicted $W$, and with $W$ plus
rejection; below each pair, the ratio predicted / identity (below 1: the weights help the
estimator).
"""),
    code(r"""
variants = [("identity", "W = I"), ("weighted", "predicted W"), ("weighted_rej", "predicted W + rejection")]
panels = [("triangulation", "rel_err_median", "median relative 3-D error"), ("pnp", "rot_deg_median", "median PnP rotation error [deg]")]
fig, axes = plt.subplots(1, 2, figsize=(12, 4), layout="constrained")
x = np.arange(len(main_rows))
for ax, (section, key, ylabel) in zip(axes, panels):
    for k, (variant, label) in enumerate(variants):
        v = [value(results[n], section, f"{variant}/{key}") for n in main_rows]
        ax.bar(x + (k - 1) * 0.27, v, width=0.27, label=label, color=f"C{k}")
    ratio = [value(results[n], section, f"weighted/{key}") / value(results[n], section, f"identity/{key}") for n in main_rows]
    ax.set_xticks(x, [f"{n}\n{r:.3f}" for n, r in zip(main_rows, ratio)])
    ax.set(ylabel=ylabel, title=f"{section} (tick: W / I ratio)")
    ax.grid(True, axis="y", alpha=0.3)
fig.legend(*axes[0].get_legend_handles_labels(), loc="outside lower center", ncols=3, fontsize=8)
plt.show()
"""),
    md(r"""
## What each strategy does to the weights

The row files hold metrics, not weights, so each trained refiner is run again on the run's
held-out data (with the run's cached CoarseFlowNet flows: the same tracks the metrics were
computed from, `experiments.evaluate.kltnet_track`). For every live observation of frames 1..:
the normalised scale $s$ (the refiner's scale output divided by its median over that row's
training set, so 1 is "typical": $s = \operatorname{tr} W$ for $W = s R_\alpha
\operatorname{diag}(\beta, 1-\beta) R_\alpha^\top$, $s = \operatorname{tr} W / 2$ for $W = sI$),
the anisotropy $\beta_{\min} = \lambda_{\min}(W) / \operatorname{tr} W \in [0, 0.5]$ (0.5: a
circle), and Spearman's rank correlation between $s$ and the tracking error (negative:
the scale ranks the observations as the error does). This needs `train/*/refiner.msgpack`, the
eval data and the flow cache (or the flow weights) in the run directory; without them the
section says what is missing.
"""),
    code(r"""
from experiments.configs import EvalConfig  # noqa: E402
from experiments.evaluate import EvalFlows, kltnet_track, load_eval_sequences  # noqa: E402
from kltnet_jax.pretrained import FlowPredictor, load_refiner  # noqa: E402
from kltnet_jax.tracker import TrackerConfig  # noqa: E402
from kltnet_jax.train import read_params_metadata  # noqa: E402


def strip(train_cfg):
    return {k: v for k, v in train_cfg.items() if k not in ("data", "workdir")}


def refiner_dir(row):
    # the training run of a row: train/<strategy>-<hash>/ whose recorded config is the row's
    want = strip(row["row_config"]["train"])
    for cfg_path in sorted((RUN_DIR / "train").glob(f"{want['strategy']}-*/config.json")):
        if strip(json.loads(cfg_path.read_text())["experiment"]) == want and (cfg_path.parent / "refiner.msgpack").exists():
            return cfg_path.parent
    return None


def ranks(a):
    r = np.empty(len(a))
    r[np.argsort(a, kind="stable")] = np.arange(len(a))
    _, inv = np.unique(a, return_inverse=True)
    return (np.bincount(inv, r) / np.bincount(inv))[inv]


def spearman(a, b):
    ra, rb = ranks(a), ranks(b)
    return float(np.corrcoef(ra, rb)[0, 1]) if ra.std() > 0 and rb.std() > 0 else float("nan")


weight_rows = [n for n in main_rows if results[n]["method"] == "kltnet"]
dirs = {n: refiner_dir(results[n]) for n in weight_rows}
ev = CONFIG["eval"]
eval_root = RUN_DIR / "data" / "eval" if (RUN_DIR / "data" / "eval").is_dir() else Path(CONFIG["eval_data"])
flow_path = Path(CONFIG["flow_weights"]) if CONFIG["flow_weights"] else RUN_DIR / "flow" / "coarse_flow_random.msgpack"
cache = RUN_DIR / "cache" / "eval_flow"
cache_ids = sorted(p.name for p in cache.glob("*") if p.is_dir())
if flow_path.exists():
    flow_id = read_params_metadata(flow_path)["sha256"][:16]
else:  # the flow weights may not travel with the run directory; its flow cache names them
    flow_id = cache_ids[0] if len(cache_ids) == 1 else None
missing = [f"refiner of {n}" for n, d in dirs.items() if d is None]
missing += [str(eval_root)] if not eval_root.exists() else []
missing += [f"{flow_path} (or a single flow cache in {cache})"] if flow_id is None else []
weights = {}
if missing:
    print("weights section skipped; missing:", ", ".join(missing))
else:
    seqs = load_eval_sequences(eval_root, EvalConfig(sequences=ev["sequences"], frames=ev["frames"], n_intervals=ev["n_intervals"]))

    def flows(seq):
        # the run's cached CoarseFlowNet flows; anything missing is computed into a scratch cache,
        # never written into the run directory
        path = cache / flow_id / f"{seq.name}_{len(seq.frames)}.npy"
        if path.exists():
            return np.load(path)
        return EvalFlows(FlowPredictor.load(flow_path), flow_id, Path(tempfile.mkdtemp()))(seq)

    tracker_cfg = TrackerConfig(**ev["tracker"])
    for n in weight_rows:
        model, params, meta = load_refiner(dirs[n] / "refiner.msgpack")
        med = float(meta.get("median_scale", 1.0))
        s_all, beta_all, err_all = [], [], []
        for seq in seqs:
            res = kltnet_track(model, params, med, seq.frames, flows(seq), seq.gt[0], tracker_cfg)
            live = np.cumprod(res.valid, axis=0).astype(bool)[1:]
            W = res.weights[1:][live]
            lam = np.linalg.eigvalsh(0.5 * (W + np.swapaxes(W, -1, -2)))
            tr = np.trace(W, axis1=-2, axis2=-1)
            s = tr if model.config.weights == "anisotropic" else tr / 2  # W = s R diag(b, 1-b) R^T, or s I
            s_all.append(s), beta_all.append(lam[:, 0] / np.maximum(tr, 1e-12))
            err_all.append(np.linalg.norm(res.tracks[1:] - seq.gt[1:], axis=-1)[live])
        weights[n] = dict(weights=model.config.weights, median_scale=med, s=np.concatenate(s_all),
                          beta=np.concatenate(beta_all), err=np.concatenate(err_all))
    def rho_text(w):
        rho = spearman(w["s"], w["err"])
        return f"{rho:+.2f}" if np.isfinite(rho) else "n/a (s constant)"

    lines = ["| row | W | training median scale | s: 10% / 50% / 90% | beta_min median | Spearman(s, error) | observations |",
             "|---|---|---|---|---|---|---|"]
    for n, w in weights.items():
        q = np.quantile(w["s"], [0.1, 0.5, 0.9])
        lines.append(f"| {n} | {w['weights']} | {w['median_scale']:.3g} | {q[0]:.3g} / {q[1]:.3g} / {q[2]:.3g} | "
                     f"{np.median(w['beta']):.3f} | {rho_text(w)} | {len(w['s'])} |")
    display(Markdown("\n".join(lines)))
"""),
    code(r"""
if weights:
    fig, (ax0, ax1, ax2) = plt.subplots(1, 3, figsize=(14, 4), layout="constrained")
    names = list(weights)
    ax0.boxplot([np.log10(np.maximum(weights[n]["s"], 1e-6)) for n in names], showfliers=False)
    ax0.set_xticks(np.arange(1, len(names) + 1), names)
    ax0.set(ylabel="log10 normalised scale s", title="scale of W per observation")
    ax1.boxplot([weights[n]["beta"] for n in names], showfliers=False)
    ax1.set_xticks(np.arange(1, len(names) + 1), names)
    ax1.set(ylabel="beta_min = lambda_min / tr W", ylim=(-0.02, 0.52), title="anisotropy (0.5 = isotropic)")
    for k, n in enumerate(names):
        w = weights[n]
        ax2.scatter(np.maximum(w["s"], 1e-6), np.maximum(w["err"], 1e-3), s=6, alpha=0.5, color=f"C{k}", label=n)
    ax2.set(xscale="log", yscale="log", xlabel="normalised scale s", ylabel="tracking error [px]", title="scale against error")
    ax2.legend(fontsize=8)
    for ax in (ax0, ax1, ax2):
        ax.grid(alpha=0.3)
    plt.show()
"""),
    md(r"""
Reading it: R2 has no weights ($W = I$, $s = 1$, $\beta_{\min} = 0.5$); R3 and R5 predict only a
scale; R4 and R6 also an orientation and anisotropy. What the strategies should differ in is the
spread of $s$ and its correlation with the error (a weight that ranks observations like the error
does is what lets the estimator discount bad ones), and, for the triangulation-supervised rows,
whether that translates into the proxy ratios above. With the smoke preset's two training steps
and random CoarseFlowNet, every row is still at its initialisation.
"""),
    code(r"""
if not KEEP:
    import shutil

    shutil.rmtree(RUN_DIR, ignore_errors=True)
    print(f"removed the scratch run {RUN_DIR}")
print(f"notebook ran in {time.perf_counter() - t_start:.1f} s")
"""),
]


NOTEBOOKS = {
    "01_differentiable_triangulation.ipynb": NB01,
    "02_tracking.ipynb": NB02,
    "03_weight_supervision.ipynb": NB03,
}


def build(cells: list[tuple[str, str]]) -> nbformat.NotebookNode:
    nb = new_notebook()
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    nb.metadata["language_info"] = {"name": "python"}
    for i, (kind, source) in enumerate(cells):
        cell = new_markdown_cell(source) if kind == "markdown" else new_code_cell(source)
        cell["id"] = f"cell-{i:02d}"  # stable ids: rebuilding an unchanged notebook changes nothing
        nb.cells.append(cell)
    nbformat.validate(nb)
    return nb


def main(argv: list[str]) -> int:
    prefixes = argv or [""]
    for name, cells in NOTEBOOKS.items():
        if any(name.startswith(p) for p in prefixes):
            nbformat.write(build(cells), HERE / name)
            print(f"wrote {HERE / name}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
