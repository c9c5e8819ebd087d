"""`kltnet bench triangulation`: the optimistix solver against the hand-written loop.

Forward and forward+gradient throughput (tracks/s) and compile time for a training-sized batch
(20,000 tracks x 23 views, float32, anisotropic weights, default 2 updates with damping 0.1), for
:func:`kltnet_jax.geometry.triangulate` with a few linear solvers for the damped step and for
:func:`kltnet_jax.geometry.triangulate_reference` in the same run.  The gradient is that of the
paper's L1 triangulation loss with respect to positions and weights (the training signal).

Ratio rows are optimistix / hand-loop throughput: the goal is >= 0.67 (within 1.5x) for
forward+gradient.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np

from kltnet_jax.bench._report import Row, time_fn
from kltnet_jax.geometry import (
    rotation_from_axis_angle,
    triangulate,
    triangulate_reference,
    triangulation_loss,
    weight_matrix,
)

SECTION = "triangulation"
VIEWS = 23

# Linear solvers tried for the damped step (J^T J + damping I) d = J^T r on the whitened system.
SOLVERS = {
    "qr": lambda: lx.QR(),  # the library default (robust in float32; see triangulate's docstring)
    "normal_cholesky": lambda: lx.Normal(lx.Cholesky()),  # fastest, squares the condition number
    "normal_lu": lambda: lx.Normal(lx.LU()),
}


def _problem(tracks: int, views: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    P = rng.normal(size=(tracks, 3)) * np.array([1.0, 1.0, 0.3]) + np.array([0.0, 0.0, 5.0])
    # A camera path: small rotations, ~1 m of translation over the track.
    R = np.asarray(rotation_from_axis_angle(rng.normal(size=(tracks, views, 3)) * 0.05))
    C = np.cumsum(rng.normal(size=(tracks, views, 3)) * 0.05, axis=1)
    t = -np.einsum("bnij,bnj->bni", R, C)
    Xc = np.einsum("bnij,bj->bni", R, P) + t
    x = Xc[..., :2] / Xc[..., 2:] + rng.normal(size=(tracks, views, 2)) * 2e-3
    W = np.asarray(weight_matrix(rng.normal(size=(tracks, views, 3))))
    mask = rng.uniform(size=(tracks, views)) > 0.1
    mask[:, :2] = True
    f32 = lambda a: jnp.asarray(a, jnp.float32)
    return f32(x), f32(R), f32(t), f32(W), jnp.asarray(mask)


def _functions(linear_solver, adjoint="unrolled"):
    def optx_point(x, R, t, W, m):
        return triangulate(x, R, t, W, m, linear_solver=linear_solver, adjoint=adjoint)

    return optx_point


def _ref_point(x, R, t, W, m):
    return jax.vmap(triangulate_reference)(x, R, t, W, m)


def _loss_grad(point_fn):
    def loss(x, W, R, t, m):
        return jnp.mean(triangulation_loss(x, point_fn(x, R, t, W, m), R, t, m))

    return jax.grad(loss, argnums=(0, 1))


def _measure(name: str, fn, args, tracks: int, repeats: int, baseline: str | None, notes: str):
    jitted = jax.jit(fn)
    t0 = time.perf_counter()
    compiled = jitted.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    sec = time_fn(lambda: jax.block_until_ready(compiled(*args)), repeats=repeats)
    rows = [
        Row(SECTION, name, tracks / sec, "tracks/s", ratio_to=baseline, notes=notes),
        Row(SECTION, f"{name}.compile", compile_s, "s", notes="lower + compile"),
    ]
    return rows, compiled


def run(quick: bool = False) -> list[Row]:
    tracks = 500 if quick else 20_000
    repeats = 2 if quick else 5
    x, R, t, W, m = _problem(tracks, VIEWS)
    size = f"{tracks}x{VIEWS} f32"
    rows: list[Row] = []

    fwd_args = (x, R, t, W, m)
    grad_args = (x, W, R, t, m)
    measured, ref_fwd = _measure("forward.hand_loop", _ref_point, fwd_args, tracks, repeats, None, size)
    rows += measured
    rows += _measure("forward_grad.hand_loop", _loss_grad(_ref_point), grad_args, tracks, repeats, None, size)[0]
    compiled_fwd = {}
    solvers = {"qr": SOLVERS["qr"]} if quick else SOLVERS
    for sname, make in solvers.items():
        fn = _functions(make())
        measured, compiled_fwd[sname] = _measure(
            f"forward.optx[{sname}]", fn, fwd_args, tracks, repeats, "forward.hand_loop", size
        )
        rows += measured
        rows += _measure(
            f"forward_grad.optx[{sname}]",
            _loss_grad(fn),
            grad_args,
            tracks,
            repeats,
            "forward_grad.hand_loop",
            size,
        )[0]
    if not quick:
        # The same derivative through optimistix's RecursiveCheckpointAdjoint (while loop with
        # checkpoints) instead of the written-out loop of adjoint="unrolled".  At 20,000 tracks
        # its first call never returned here (0% CPU after 20 min, jax/jaxlib 0.10.2 on CPU), so
        # it runs on 2,000 tracks beside a hand-loop baseline of the same size.
        small = 2_000
        sx, sR, st, sW, sm = _problem(small, VIEWS)
        sargs = (sx, sW, sR, st, sm)
        ssize = f"{small}x{VIEWS} f32"
        rows += _measure(f"forward_grad.hand_loop@{small}", _loss_grad(_ref_point), sargs, small, repeats, None, ssize)[
            0
        ]
        fn = _functions(SOLVERS["qr"](), adjoint="checkpointed")
        rows += _measure(
            f"forward_grad.optx[qr,checkpointed]@{small}",
            _loss_grad(fn),
            sargs,
            small,
            repeats,
            f"forward_grad.hand_loop@{small}",
            ssize,
        )[0]
    # Agreement of the two paths on this problem (float32), so a fast wrong answer cannot pass.
    diff = np.abs(np.asarray(compiled_fwd["qr"](*fwd_args) - ref_fwd(*fwd_args))).max(-1)
    rows.append(
        Row(SECTION, "abs_diff_optx_vs_hand_loop.p50", float(np.median(diff)), "m", notes="float32, depth ~5 m")
    )
    rows.append(Row(SECTION, "abs_diff_optx_vs_hand_loop.max", float(diff.max()), "m", notes="float32, depth ~5 m"))
    return rows
