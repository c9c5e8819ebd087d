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
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, Float


def corr_padding(radius: int) -> int:
    """Zero padding stored on each side of every pyramid level (see the module docstring)."""
    return 2 * radius + 2


def all_pairs_correlation(
    f1: Float[Array, "H W C"], f2: Float[Array, "h w C"]
) -> Float[Array, "H W h w"]:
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
    is the cost: 1200 x 1500 x 128 at 640x480) for ~1e-3 relative error.
    """
    H, W, C = f1.shape
    p = corr_padding(radius)
    out_dtype = f1.dtype
    dt = out_dtype if compute_dtype is None else jnp.dtype(compute_dtype)
    a = (f1.reshape(H * W, C) / jnp.sqrt(jnp.float32(C)).astype(out_dtype)).astype(dt)
    out = []
    g = f2
    for level in range(levels):
        if level > 0:
            g = avg_pool2(g)
        h, w = g.shape[0], g.shape[1]
        vol = lax.dot_general(
            a, g.reshape(h * w, C).astype(dt), (((1,), (1,)), ((), ())), preferred_element_type=out_dtype
        )
        # Padding the product (a copy) is cheaper than multiplying by zero-padded features.
        out.append(jnp.pad(vol.reshape(H * W, h, w), ((0, 0), (p, p), (p, p))))
    return tuple(out)


def _lookup_level(
    vol: Float[Array, "N hp wp"], coords: Float[Array, "N 2"], radius: int
) -> Float[Array, "N k k"]:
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
