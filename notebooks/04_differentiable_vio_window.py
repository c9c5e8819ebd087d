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
# # Differentiating the VIO window: what each observation's W does to the trajectory
#
# The JAX back end (`VioConfig(backend="jax")`, `kltnet_jax.vio.jax_backend`) holds the sliding
# window of the visual-inertial estimator as arrays: keyframe states, IMU factors, landmarks and
# one projection factor per observation weighted by the tracker's W. `solve_window` minimises
# the window's graph error by Levenberg-Marquardt and is differentiable, by the implicit function
# theorem at the optimum or through the unrolled iterations.
#
# This notebook
#
# 1. runs the VIO on a short rendered sequence with noisy ground-truth tracks, on the JAX back end;
# 2. takes the last window, spoils a few observations, and differentiates the window's position
#    error against ground truth with respect to every observation's W (its log-scale);
# 3. draws that gradient on the newest keyframe's image;
# 4. checks the two adjoints against each other;
# 5. takes a few gradient steps on the per-observation scales: what supervising W through the
#    estimator does on one window, and why it needs a network and many windows.
#
# About a minute on a 2-core CPU, most of it rendering and compiling.

# %%
# %matplotlib inline
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

import data_gen as dg
from data_gen.euroc import read_euroc
from data_gen.euroc_write import write_euroc_sequence
from kltnet_jax import vio
from kltnet_jax.vio.jax_backend import WindowSolverConfig, compact, solve_window

jax.config.update("jax_enable_x64", True)  # the window is solved in float64, as the back end does

# %% [markdown]
# ## 1. A short sequence on the JAX back end
#
# 40 frames (2 s) of the `vio` preset at 200x160, tracked by `data_gen`'s oracle (exact
# projections of the scene points, VINS-Mono's refill) with 0.5 px of pixel noise.

# %%
root = Path(tempfile.mkdtemp(prefix="kltnet-nb04-")) / "seq"
write_euroc_sequence(root, dg.preset("vio", sequences=1, frames=40, width=200, height=160), 0)
sequence = read_euroc(root)
scene, _ = dg.load_euroc_extras(sequence)
frontend = dg.GroundTruthFrontEnd(scene, capacity=60, cfg=dg.TrackConfig(min_distance=12), noise_px=0.5)
config = vio.SequenceRunConfig(vio=vio.VioConfig(backend="jax"))
run = vio.run_sequence(sequence, frontend, config, label="oracle + 0.5 px")
m = run.metrics[0]
print(
    f"ATE SE(3) {100 * m['keyframes']['ate_se3_rmse_m']:.2f} cm over {m['keyframes']['path_length_m']:.2f} m, "
    f"{m['landmarks']} landmarks, {m['projection_factors']} projection factors, warnings: {run.warnings}"
)

# %% [markdown]
# ## 2. The last window, a few spoilt observations, and the gradient of its error
#
# `vio.replay_backend` feeds the same observations to a fresh back end; `VioStream.window()`
# returns the window its last solve started from, with the frame and track behind each slot;
# `jax_backend.compact` drops its empty slots.
# We move ten observations of the newest keyframe 2.5 px to the right, all the same way (features
# on something that moves; within the robust kernel's reach, so they pull), solve, and take the
# derivative of the window's position error (each keyframe's position relative to the oldest,
# against the truth's) with respect to each observation's log-scale ``s`` (``W -> exp(s) W``,
# the kernel's threshold scaled with it so that it stays in pixels).

# %%
stream = vio.replay_backend(sequence, run, config)
view = stream.window()
# Without the empty landmark and observation slots of the estimator's fixed capacity: the
# implicit adjoint's Hessian then spans the real unknowns only.
problem = compact(view.problem)
real = np.flatnonzero(np.asarray(problem.obs_mask))
newest = int(view.state_frame[view.state_frame >= 0].max())
in_newest = real[view.obs_frame[real] == newest]
rng = np.random.default_rng(0)
spoilt = rng.choice(in_newest, size=min(10, len(in_newest)), replace=False)
px = np.asarray(problem.obs_px).copy()
px[spoilt] += np.array([2.5, 0.0])  # one coherent shift: features on something that moves
problem = problem._replace(obs_px=jnp.asarray(px))

t_frames = sequence.cam_t_ns[view.state_frame[view.state_frame >= 0]]
gt_rows = np.searchsorted(sequence.gt_t_ns, t_frames)
truth = np.zeros(problem.states.p.shape)
truth[: len(gt_rows)] = sequence.gt_T_world_imu[gt_rows, :3, 3]
state_mask = view.state_frame >= 0
solver = WindowSolverConfig(max_iterations=30, relative_tolerance=1e-12)


def position_error(log_scale, adjoint="implicit", config=solver):
    scale = jnp.exp(log_scale)
    p = problem._replace(
        obs_information=scale[:, None, None] * problem.obs_information,
        obs_kernel_k=jnp.sqrt(scale) * problem.obs_kernel_k,
    )
    sol = solve_window(p, config, adjoint)
    # Positions relative to the window's oldest state: what this window's observations decide
    # (the drift before it sits in the marginal prior).
    err = jnp.sum(((sol.states.p - sol.states.p[0]) - (truth - truth[0])) ** 2, axis=1)
    return jnp.sum(jnp.where(state_mask, err, 0.0))


s0 = jnp.zeros(problem.obs_mask.shape[0])
value_and_grad = jax.jit(jax.value_and_grad(position_error))
value, grad = value_and_grad(s0)
grad = np.asarray(grad)
print(
    f"window: {int(state_mask.sum())} keyframes, {len(real)} observations; position error {1e3 * np.sqrt(value):.2f} mm"
)
others = real[~np.isin(real, spoilt)]
neighbours = in_newest[~np.isin(in_newest, spoilt)]
print(
    f"d error / d log W, mean: spoilt {grad[spoilt].mean():+.2e}, the newest keyframe's others "
    f"{grad[neighbours].mean():+.2e}, older keyframes' {grad[others[~np.isin(others, in_newest)]].mean():+.2e}"
)

# %% [markdown]
# ## 3. The gradient on the image
#
# Each observation of the newest keyframe, coloured by ``d error / d log W``: red, trusting it
# more makes the window's trajectory worse; blue, better. The spoilt ones are circled; the
# printout above compares them with their neighbours in the same keyframe.

# %%
frame_index = int(newest)
image = sequence.frame(frame_index, gray=True)
sel = in_newest
lim = float(np.abs(grad[sel]).max())
fig, ax = plt.subplots(figsize=(8, 6))
ax.imshow(image, cmap="gray")
sc = ax.scatter(px[sel, 0], px[sel, 1], c=grad[sel], cmap="coolwarm", vmin=-lim, vmax=lim, s=40, edgecolors="k")
ax.scatter(px[spoilt, 0], px[spoilt, 1], s=220, facecolors="none", edgecolors="yellow", linewidths=2)
fig.colorbar(sc, ax=ax, label="d (window position error, m^2) / d log W")
ax.set_title(f"frame {frame_index}: the newest keyframe's observations")
ax.set_axis_off()
plt.show()

# %% [markdown]
# ## 4. Implicit against unrolled
#
# At a converged solve the unrolled derivative of the iterations approaches the implicit
# derivative of the optimum. (After three iterations, what the back end runs per keyframe, the
# unrolled derivative is that of where the solver got to, another quantity:
# `tests/vio/test_jax_window.py` shows what each adjoint sees of a global scale of W.)

# %%
unrolled = np.asarray(jax.jit(jax.grad(lambda s: position_error(s, "unrolled")))(s0))
rel = np.linalg.norm(unrolled[real] - grad[real]) / np.linalg.norm(grad[real])
print(f"unrolled (30 iterations) against implicit: relative difference {rel:.1e}")

# %% [markdown]
# ## 5. Supervising W through the window
#
# Gradient descent on the per-observation log-scales, the window's position error as the loss.
# The printout says how much weight the spoilt observations lose against the others. With one
# free scale per observation, the window can fit its trajectory to the truth through any of them:
# a per-observation scale fitted on one window is overfitting, not learning. This is why R10
# predicts W with a network from the image patches and supervises it over many windows.

# %%
s = s0
lr = 0.5 / float(np.abs(grad).max())
history = []
for _ in range(10):
    v, g = value_and_grad(s)
    history.append(float(v))
    s = s - lr * g
s = np.asarray(s)
print(f"position error {1e3 * np.sqrt(history[0]):.2f} mm -> {1e3 * np.sqrt(history[-1]):.2f} mm")
print(f"mean W scale: spoilt {np.exp(s[spoilt]).mean():.2f}, others {np.exp(s[others]).mean():.2f}")
fig, ax = plt.subplots(figsize=(5, 3))
ax.plot(1e3 * np.sqrt(history), marker="o")
ax.set_xlabel("gradient step")
ax.set_ylabel("window position error (mm)")
plt.show()
