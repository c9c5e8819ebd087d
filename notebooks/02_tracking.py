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
# # Tracking: KLTNet against OpenCV KLT, the errors, and the weights
#
# One short held-out sequence from `data_gen` (the `eval` preset: evaluation texture pool, the
# handheld-like camera of the evaluation protocol), its frame-0 GFTT features tracked
#
# - with **KLTNet** (`Tracker.pretrained()`: the shipped CoarseFlowNet and the anisotropic,
#   triangulation-supervised TriPatchRefiner, `kltnet_jax/weights/`), and
# - with **OpenCV KLT** (pyramidal Lucas-Kanade with VINS-Mono's settings),
#
# scored against the exact ground truth (`kltnet_jax.eval.metrics`: tracks visible in every frame are
# evaluated, frame 0 is the detection and not scored, a lost track is a miss from then on). Then the
# confidence weights: what they look like on the image, and whether they say anything about the
# error. Runs in about a minute on a 2-core CPU (rendering the sequence and compiling the tracker
# take most of it).

# %%
# %matplotlib inline
import dataclasses
import itertools
import time

import matplotlib.pyplot as plt
import numpy as np
from IPython.display import Markdown, display
from scipy.stats import spearmanr

import data_gen as dg
from kltnet_jax import Tracker
from kltnet_jax.eval import baselines, metrics
from kltnet_jax.viz import (
    markdown_table,
    precision_curve_figure,
    temporal_boxplot_figure,
    track_colors,
    weight_ellipses,
)

t_start = time.perf_counter()

# %% [markdown]
# ## A held-out sequence
#
# 30 frames at 320x240. The ground-truth tracks come from the rendered depth and poses. Two settings
# of the GT features differ from the preset's defaults, both because the frames are small and few:
# GFTT's minimum distance is 10 px (VINS-Mono's 30 px is meant for 640x480 and leaves a handful of
# features here), and no minimum parallax is required (that filter exists for triangulation
# supervision; 30 frames of a slow handheld camera have little parallax, and tracking does not need
# any).

# %%
cfg = dg.preset("eval", frames=30, width=320, height=240)
seq = dg.generate_sequence(cfg.sequence, seed=5)
gt = dg.compute_tracks(seq, dataclasses.replace(cfg.tracks, min_distance=10.0, min_parallax=0.0))
evaluated = metrics.evaluated_tracks(gt.visible)
T, P = gt.visible.shape
print(
    f"{T} frames {seq.frames.shape[2]}x{seq.frames.shape[1]}, {P} features in frame 0, "
    f"{evaluated.sum()} visible in every frame (evaluated); rendered in {time.perf_counter() - t_start:.0f} s"
)

# %% [markdown]
# ## Tracking
#
# The offline tracker runs CoarseFlowNet over consecutive frame pairs and the refiner's recurrence as
# one compiled `lax.scan`; the first call compiles it for this sequence length, the second is timed.
# Both trackers start from the GT frame-0 positions.

# %%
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

# %% [markdown]
# ## Metrics
#
# Precision is the share of scored observations within 1/2/3/5 px; *median first/last* is the
# median error over the first/last fifth of the frames (the paper's short and long intervals);
# survival is the share of evaluated tracks still alive at the last frame. ms/frame is measured on
# whatever this machine is doing besides (the tracker benchmark, `kltnet bench tracker`, is the
# place for timings).

# %%
methods = {"KLTNet": res, "OpenCV KLT": klt}
ms = {"KLTNet": ms_net, "OpenCV KLT": ms_klt}
summary = {name: metrics.summarize(r.tracks, r.valid, gt.tracks, gt.visible) for name, r in methods.items()}
errors = {name: metrics.tracking_errors(r.tracks, r.valid, gt.tracks, gt.visible) for name, r in methods.items()}

cols = [
    ("prec@1px", "< 1 px"),
    ("prec@2px", "< 2 px"),
    ("prec@3px", "< 3 px"),
    ("prec@5px", "< 5 px"),
    ("ap_tapvid", "AP (TAP-Vid)"),
    ("median_first", "median first [px]"),
    ("median_last", "median last [px]"),
    ("survival_final", "survival"),
]
share = {"prec@1px", "prec@2px", "prec@3px", "prec@5px", "survival_final"}  # printed as percentages
table = markdown_table(
    ["method", *(c[1] for c in cols), "ms/frame"],
    [[name, *(s[k] for k, _ in cols), ms[name]] for name, s in summary.items()],
    formats=[None, *("{:.1%}" if k in share else "{:.3f}" for k, _ in cols), "{:.1f}"],
)
n_tracks, n_obs = summary["KLTNet"]["n_tracks"], summary["KLTNet"]["n_obs"]
display(Markdown(f"{table}\n\n{n_tracks} tracks, {n_obs} scored observations each."))

# %%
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
    print(
        f"{name:11s} median per interval [px]:",
        "  ".join(f"{m:.2f}" for m in te["median"]),
        "| lost:",
        "  ".join(f"{100 * s:.0f}%" for s in te["lost_share"]),
    )

# %% [markdown]
# ## Tracks and weights on the image
#
# The last frame with each evaluated KLTNet track's path (coloured by track), its final position
# (dot), the ground truth (white cross), and its confidence weight $W$ drawn as the ellipse
# $\{r : r^\top W r = 1\}$ (`kltnet_jax.viz.weight_ellipses`, as in the rerun recordings): $W$ weighs
# residuals in normalised image coordinates and is divided by the training-set median scale, so
# the ellipse is mapped to pixels with a fixed factor (`scale_px`: a median-scale isotropic $W$ draws
# a circle of that radius). A small ellipse is a confident observation; its long axis is the
# direction the tracker is least sure about.

# %%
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
ax.scatter(
    gt.tracks[t_show, ids, 0], gt.tracks[t_show, ids, 1], marker="x", color="white", s=20, linewidths=1, zorder=4
)
ax.set_title(f"frame {t_show}: KLTNet tracks, W ellipses (scale_px = {scale_px:g}), GT as white crosses")
ax.set_axis_off()
plt.show()

# %% [markdown]
# ## Do the weights know the error?
#
# Each KLTNet observation's weight is $W = s\, R_\alpha \operatorname{diag}(\beta, 1-\beta) R_\alpha^\top$
# with normalised scale $s = \operatorname{tr} W$ (median 1 on the training set). If the weights are
# informative, observations with a small $s$ should have larger errors: below, the scale against the
# pixel error of every live observation of frames 1.., with the median error per scale quintile, and
# Spearman's rank correlation (negative = larger weight, smaller error). The right panel checks the
# anisotropy: the error's component along $W$'s weak eigenvector (the ellipse's long axis) against
# its component along the strong one; for an informative $W$ the first is the larger.

# %%
obs = alive[1:, evaluated]  # live observations of the evaluated tracks, frames 1..
W = res.weights[1:, evaluated][obs]  # (n, 2, 2)
e_vec = (res.tracks[1:, evaluated] - gt.tracks[1:, evaluated])[obs]
err = np.linalg.norm(e_vec, axis=-1)
s = np.trace(W, axis1=-2, axis2=-1)
rho = spearmanr(s, err).statistic  # rank correlation, ties ranked by their average

lam, vec = np.linalg.eigh(0.5 * (W + np.swapaxes(W, -1, -2)))  # ascending: vec[..., 0] is the weak direction
along_weak = np.abs(np.einsum("ni,ni->n", e_vec, vec[..., 0]))
along_strong = np.abs(np.einsum("ni,ni->n", e_vec, vec[..., 1]))
anisotropy = lam[:, 1] / np.maximum(lam[:, 0], 1e-12)

fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(11, 4))
ax0.scatter(s, np.maximum(err, 1e-3), s=6, alpha=0.5)
edges = np.quantile(s, np.linspace(0, 1, 6))
centres, medians = [], []
for lo, hi in itertools.pairwise(edges):
    m = (s >= lo) & (s <= hi)
    if m.any():
        centres.append(np.median(s[m])), medians.append(np.median(err[m]))
ax0.plot(centres, np.maximum(medians, 1e-3), color="C3", marker="o", label="median per scale quintile")
ax0.set(
    xscale="log",
    yscale="log",
    xlabel="normalised scale s = tr W",
    ylabel="tracking error [px]",
    title=f"Spearman rho = {rho:+.2f} ({len(err)} observations)",
)
ax0.legend(fontsize=8)
lim = max(along_weak.max(), along_strong.max(), 1e-2) * 1.1
ax1.scatter(np.maximum(along_strong, 1e-4), np.maximum(along_weak, 1e-4), c=np.log10(anisotropy), s=6, cmap="viridis")
ax1.plot([1e-4, lim], [1e-4, lim], color="grey", linewidth=0.8)
ax1.set(
    xscale="log",
    yscale="log",
    xlabel="|error| along W's strong axis [px]",
    ylabel="|error| along W's weak axis [px]",
    title="colour: log10 anisotropy (eigenvalue ratio)",
)
for ax in (ax0, ax1):
    ax.grid(alpha=0.3)
plt.show()
print(
    f"median scale {np.median(s):.3g} (quartiles {np.quantile(s, 0.25):.3g}-{np.quantile(s, 0.75):.3g}); "
    f"median eigenvalue ratio {np.median(anisotropy):.2f}"
)
print(
    f"median |error| along weak axis {np.median(along_weak):.3f} px, along strong axis "
    f"{np.median(along_strong):.3f} px; "
    f"weak > strong for {np.mean(along_weak > along_strong):.0%} of the observations"
)

# %%
print(f"notebook ran in {time.perf_counter() - t_start:.1f} s")
