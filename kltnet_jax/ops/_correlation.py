"""All-pairs correlation pyramid and windowed lookup (RAFT / SEA-RAFT style; pure jnp).

Coordinates are ``(x, y)`` = (column, row) with pixel centres at integers, in pixels of the level-0
feature grid (the resolution of ``f1``/``f2``).  Level ``l`` pools ``f2`` by ``2**l`` (area average),
so a level-0 position ``c`` maps to ``(c + 0.5) / 2**l - 0.5`` at level ``l`` (centres, not corners).

Pooling the features is the same as pooling the correlation volume (the dot product is linear), and
it is cheaper.  Each level's volume is stored zero-padded by ``2 * radius + 2`` on every side so a
lookup is one contiguous ``(2r+2)^2`` slice per query plus a bilinear blend (XLA CPU: ~0.3 ms per
level for 1200 queries, ~3x faster than gathering the taps one by one); with coordinates clamped
to ``[-(r+1), size + r]`` a window that leaves the padded range would be all zeros anyway, so the
result equals sampling with zeros outside the feature map (checked against a direct computation in
``tests/ops/test_correlation.py``).  Producing the padding in the matmul (zero feature columns)
would be ~2.5x the matmul work; padding the product is a cheaper copy.

A bfloat16 matmul on a CPU without bfloat16 instructions (no AVX512-BF16 or AMX: XLA:CPU emulates
it) runs ~1.7x slower than float32 there (1200 x 1200 x 128: 5.2 vs 3.0 ms on an AVX2 EPYC).
``KLTNET_JAX_BF16_MATMUL=auto`` (or ``rounded``) rounds the inputs to bfloat16 and multiplies
them in float32 there instead: a product of two bfloat16 numbers is exact in float32 and both
accumulate in float32, so the result is the same up to the order of the float32 sums
(``tests/ops/test_correlation.py``).  That order is chaotic along a few tracks (one of 134 moved
by up to 8.9e-3 px in 24 frames, docs/log/benchmarks.md), above the tracker's 1e-3 px bound for
"tracks unchanged", so the default stays XLA's bfloat16 matmul: the speed (3-16% of the
tracker's step on an AVX2 CPU) is opt-in.
"""

from __future__ import annotations

import functools
import os
import sys

import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, Float


@functools.cache
def cpu_has_bf16_matmul() -> bool:
    """Whether this CPU has bfloat16 matmul instructions (x86 AVX512-BF16 or AMX-BF16; Linux's
    ``/proc/cpuinfo``).  Where it cannot tell (another OS), it answers True: the bfloat16 matmul is
    then left to XLA, as before this check existed."""
    if not sys.platform.startswith("linux") or not os.path.exists("/proc/cpuinfo"):
        return True
    with open("/proc/cpuinfo") as f:
        for line in f:
            if line.startswith("flags"):
                flags = set(line.split(":", 1)[1].split())
                return bool(flags & {"avx512_bf16", "amx_bf16"})
    return True


BF16_MATMUL_ENV = "KLTNET_JAX_BF16_MATMUL"


def _bf16_inputs_f32_matmul() -> bool:
    """Whether a bfloat16-input matmul runs as a float32 matmul of bfloat16-rounded inputs (module
    docstring).  ``KLTNET_JAX_BF16_MATMUL``: ``xla`` (default: XLA's bfloat16 matmul, the reference
    numbers), ``auto`` (the float32 one on the CPU backend of a CPU without bfloat16 instructions),
    ``rounded`` (always the float32 one).  The two agree to float32 summation order (~1e-6
    relative), which moves tracks by up to ~1e-2 px (docs/log/benchmarks.md).  Read at trace time."""
    mode = os.environ.get(BF16_MATMUL_ENV, "xla").strip().lower() or "xla"
    if mode not in ("auto", "xla", "rounded"):
        raise ValueError(f"{BF16_MATMUL_ENV} must be 'auto', 'xla' or 'rounded', got {mode!r}")
    if mode != "auto":
        return mode == "rounded"
    return jax.default_backend() == "cpu" and not cpu_has_bf16_matmul()


def corr_padding(radius: int) -> int:
    """Zero padding stored on each side of every pyramid level (see the module docstring)."""
    return 2 * radius + 2


def all_pairs_correlation(f1: Float[Array, "H W C"], f2: Float[Array, "h w C"]) -> Float[Array, "H W h w"]:
    """Reference all-pairs correlation ``<f1[p], f2[q]> / sqrt(C)`` (no padding, no pyramid)."""
    C = f1.shape[-1]
    return jnp.einsum("ijc,klc->ijkl", f1, f2) / jnp.sqrt(jnp.float32(C)).astype(f1.dtype)


def avg_pool2(f: Float[Array, "H W C"]) -> Float[Array, "h w C"]:
    """2x2 area average; an odd size is zero-padded at the far edge first (border cells average in a
    zero, as pooling a zero-padded volume would)."""
    H, W, C = f.shape
    f = jnp.pad(f, ((0, H % 2), (0, W % 2), (0, 0)))
    return f.reshape(f.shape[0] // 2, 2, f.shape[1] // 2, 2, C).mean(axis=(1, 3))


def correlation_pyramid(
    f1: Float[Array, "H W C"],
    f2: Float[Array, "H W C"],
    *,
    levels: int = 2,
    radius: int = 4,
    compute_dtype: jnp.dtype | str | None = None,
) -> tuple[Float[Array, "HW _ _"], ...]:
    """Per-level correlation volumes between every ``f1`` pixel and ``f2`` pooled by ``2**l``.

    Level ``l`` has shape ``(H*W, h_l + 2p, w_l + 2p)`` with ``p = corr_padding(radius)`` zero rows and
    columns on each side; entry ``[i*W + j, p + y, p + x]`` is ``<f1[i, j], pool_l(f2)[y, x]> / sqrt(C)``.

    ``compute_dtype`` (default: ``f1.dtype``) is the matmul input type; products are accumulated and
    returned in ``f1.dtype``.  ``"bfloat16"`` is ~2x faster on CPUs with AMX/AVX512-BF16 (the matmul
    is the cost: 1200 x 1500 x 128 at 640x480) for ~1e-3 relative error; on other CPUs it is
    computed as a float32 matmul of bfloat16-rounded inputs (module docstring).
    """
    H, W, C = f1.shape
    p = corr_padding(radius)
    out_dtype = f1.dtype
    dt = out_dtype if compute_dtype is None else jnp.dtype(compute_dtype)
    rounded = dt == jnp.bfloat16 and out_dtype == jnp.float32 and _bf16_inputs_f32_matmul()
    cast = (lambda x: x.astype(dt).astype(out_dtype)) if rounded else (lambda x: x.astype(dt))
    a = cast(f1.reshape(H * W, C) / jnp.sqrt(jnp.float32(C)).astype(out_dtype))
    out = []
    g = f2
    for level in range(levels):
        if level > 0:
            g = avg_pool2(g)
        h, w = g.shape[0], g.shape[1]
        vol = lax.dot_general(a, cast(g.reshape(h * w, C)), (((1,), (1,)), ((), ())), preferred_element_type=out_dtype)
        # Padding the product (a copy) is cheaper than multiplying by zero-padded features.
        out.append(jnp.pad(vol.reshape(H * W, h, w), ((0, 0), (p, p), (p, p))))
    return tuple(out)


def _lookup_level(vol: Float[Array, "N hp wp"], coords: Float[Array, "N 2"], radius: int) -> Float[Array, "N k k"]:
    r, p = radius, corr_padding(radius)
    h, w = vol.shape[1] - 2 * p, vol.shape[2] - 2 * p
    # Beyond these bounds every tap of the window is outside the map (zero), so clamping is exact
    # and keeps each slice inside the padded volume (dynamic_slice would otherwise shift it).
    cx = jnp.clip(coords[:, 0], -(r + 1), w + r)
    cy = jnp.clip(coords[:, 1], -(r + 1), h + r)
    x0, y0 = jnp.floor(cx), jnp.floor(cy)
    fx = (cx - x0)[:, None, None]
    fy = (cy - y0)[:, None, None]
    sx = x0.astype(jnp.int32) - r + p
    sy = y0.astype(jnp.int32) - r + p
    g = jax.vmap(lambda v, a, b: lax.dynamic_slice(v, (a, b), (2 * r + 2, 2 * r + 2)))(vol, sy, sx)
    # All taps of one query share the fractional part, so the bilinear blend is four shifted slices.
    return (
        g[:, :-1, :-1] * ((1 - fx) * (1 - fy))
        + g[:, :-1, 1:] * (fx * (1 - fy))
        + g[:, 1:, :-1] * ((1 - fx) * fy)
        + g[:, 1:, 1:] * (fx * fy)
    )


def lookup_pyramid(
    pyramid: tuple[Float[Array, "HW _ _"], ...],
    coords: Float[Array, "H W 2"],
    *,
    radius: int = 4,
) -> Float[Array, "H W K"]:
    """Sample a ``(2r+1)^2`` window per level around ``coords`` (level-0 feature pixels, x then y).

    Output channel ``l * (2r+1)^2 + (dy + r) * (2r+1) + (dx + r)`` is the level-``l`` correlation at
    ``coords_l + (dx, dy)``, bilinearly interpolated, zero outside the feature map.
    """
    H, W = coords.shape[0], coords.shape[1]
    c = coords.reshape(H * W, 2)
    k = 2 * radius + 1
    outs = []
    for level, vol in enumerate(pyramid):
        s = 2.0**level
        cl = (c + 0.5) / s - 0.5
        outs.append(_lookup_level(vol, cl, radius).reshape(H, W, k * k))
    return jnp.concatenate(outs, axis=-1)
