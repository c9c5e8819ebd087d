"""Vectorised ray caster for quad scenes (JAX on CPU): exact z-depth, supersampled mipmapped colour.

Per frame, NumPy (float64) turns each quad into three linear forms of the homogeneous pixel
``p = (u, v, 1)`` (pixel centres at integers):

* ``w(p) = 1 / z``          inverse z-depth of the ray's hit with the quad's plane,
* ``a(p) = s(p) w(p)``,     ``b(p) = t(p) w(p)`` with ``(s, t)`` the quad's local coordinates.

A ray hits the quad where ``w > 0`` and ``0 <= a, b <= w`` (no division), and the nearest hit is
the largest ``w``.  This is exact analytic ray casting, so depth at pixel centres has only float32
rounding.  Colour is averaged over ``ss x ss`` sub-samples, each a trilinear (mipmap) lookup with
the level from the analytic texture-coordinate footprint, so detail neither aliases nor shimmers.
Depth is computed separately at pixel centres (not averaged over sub-samples) so ground truth is
consistent with the projection of the scene.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Float

from kltnet_jax.geometry import invert_pose

from .config import RenderConfig
from .scene import Scene
from .textures import Atlas, build_atlas

_W_FAR = 1e-4  # 1 / (10 km): anything farther counts as "no surface"


def quad_forms(
    scene: Scene,
    K: Float[np.ndarray, "3 3"],
    T_cam_world: Float[np.ndarray, "4 4"],
    width: int,
    height: int,
    near: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Linear forms ``(Q', 9)`` = (w, a, b coefficients) and texture params ``(Q', 6)`` of visible quads.

    Texture params: slot, texels per unit s, texels per unit t, texel offsets (x, y), shade.
    Culls back faces of one-sided quads, quads wholly outside the view frustum and edge-on quads.
    """
    R, t = T_cam_world[:3, :3], T_cam_world[:3, 3]
    o = scene.origin @ R.T + t
    eu, ev = scene.edge_u @ R.T, scene.edge_v @ R.T
    n = np.cross(eu, ev)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    dn = np.einsum("qi,qi->q", n, o)
    keep = np.abs(dn) > 1e-9
    keep &= scene.two_sided | (dn < 0)  # camera on the normal's side: n . (0 - o) > 0
    corners = (
        o[:, None]
        + np.array([0, 1, 0, 1])[None, :, None] * eu[:, None]
        + np.array([0, 0, 1, 1])[None, :, None] * ev[:, None]
    )
    x, y, z = corners[..., 0], corners[..., 1], corners[..., 2]
    Ki = np.linalg.inv(K)
    # Frustum planes through the centre: the image spans [-0.5, W-0.5] x [-0.5, H-0.5].
    xl, yt = Ki @ np.array([-0.5, -0.5, 1.0]), Ki @ np.array([width - 0.5, height - 0.5, 1.0])
    outside = (
        np.all(z < near, 1)
        | np.all(x < xl[0] * z, 1)
        | np.all(x > yt[0] * z, 1)
        | np.all(y < xl[1] * z, 1)
        | np.all(y > yt[1] * z, 1)
    )
    keep &= ~outside
    idx = np.nonzero(keep)[0]
    o, eu, ev, n, dn = o[idx], eu[idx], ev[idx], n[idx], dn[idx]
    wv = (n @ Ki) / dn[:, None]  # w(p) = n^T K^-1 p / (n . o)
    lu, lv = np.einsum("qi,qi->q", eu, eu), np.einsum("qi,qi->q", ev, ev)
    av = ((eu @ Ki) - np.einsum("qi,qi->q", eu, o)[:, None] * wv) / lu[:, None]
    bv = ((ev @ Ki) - np.einsum("qi,qi->q", ev, o)[:, None] * wv) / lv[:, None]
    forms = np.concatenate([wv, av, bv], axis=1)
    S = scene.textures[0].shape[0]
    tex = np.stack(
        [
            scene.slot[idx].astype(float),
            scene.tiles[idx, 0] * S,
            scene.tiles[idx, 1] * S,
            scene.tex_offset[idx, 0],
            scene.tex_offset[idx, 1],
            scene.shade[idx],
        ],
        axis=1,
    )
    return forms, tex


def _mirror(i, n):
    # n is a power of two, so a bit mask is the (non-negative) modulo; integer division is slow on CPU.
    m = i & (2 * n - 1)
    return jnp.where(m >= n, 2 * n - 1 - m, m)


def _bilinear(table, offsets, slot, X, Y, level, size: int):
    """Bilinear lookup at level-0 texel coordinates ``(X, Y)`` in mip ``level`` (mirrored repeat)."""
    n = jnp.right_shift(jnp.int32(size), level)
    scale = n.astype(jnp.float32) / size
    x, y = X * scale - 0.5, Y * scale - 0.5  # texel centres at half-integers of the continuous coords
    x0, y0 = jnp.floor(x), jnp.floor(y)
    fx, fy = (x - x0)[..., None], (y - y0)[..., None]
    x0, y0 = x0.astype(jnp.int32), y0.astype(jnp.int32)
    base = offsets[level] + slot * n * n
    xa, xb = _mirror(x0, n), _mirror(x0 + 1, n)
    ya, yb = _mirror(y0, n) * n, _mirror(y0 + 1, n) * n

    def fetch(yy, xx):
        v = table[base + yy + xx]
        return jnp.stack([v & 255, (v >> 8) & 255, (v >> 16) & 255], -1).astype(jnp.float32)

    top = fetch(ya, xa) * (1 - fx) + fetch(ya, xb) * fx
    bot = fetch(yb, xa) * (1 - fx) + fetch(yb, xb) * fx
    return top * (1 - fy) + bot * fy


def _nearest_hit(forms, n_active, U, V, w_near):
    def body(q, carry):
        bw, bi = carry
        f = forms[q]
        w = f[0] * U + f[1] * V + f[2]
        a = f[3] * U + f[4] * V + f[5]
        b = f[6] * U + f[7] * V + f[8]
        ok = (w > bw) & (w < w_near) & (a >= 0) & (a <= w) & (b >= 0) & (b <= w)
        return jnp.where(ok, w, bw), jnp.where(ok, q, bi)

    shape = jnp.broadcast_shapes(U.shape, V.shape)
    init = (jnp.full(shape, _W_FAR, jnp.float32), jnp.full(shape, -1, jnp.int32))
    return lax.fori_loop(0, n_active, body, init)


def _shade(forms, tex, n_active, w_near, table, offsets, u, v, step, size, levels):
    """Colour ``(H, W, 3)`` of rays through pixel positions ``(u, v)``; ``step`` = sub-sample spacing."""
    _, bi = _nearest_hit(forms, n_active, u, v, w_near)
    hit = bi >= 0
    q = jnp.maximum(bi, 0)
    col = lambda c: jnp.take(forms[:, c], q)  # noqa: E731  (scalar gathers from tiny tables are cheap)
    w = col(0) * u + col(1) * v + col(2)
    z = 1.0 / jnp.where(hit, w, 1.0)
    s = (col(3) * u + col(4) * v + col(5)) * z
    t = (col(6) * u + col(7) * v + col(8)) * z
    slot = jnp.take(tex[:, 0], q).astype(jnp.int32)
    su, sv = jnp.take(tex[:, 1], q), jnp.take(tex[:, 2], q)
    # Analytic derivatives of the texel coordinates per sub-sample step.
    dxu, dxv = su * (col(3) - s * col(0)) * z * step, su * (col(4) - s * col(1)) * z * step
    dyu, dyv = sv * (col(6) - t * col(0)) * z * step, sv * (col(7) - t * col(1)) * z * step
    rho2 = jnp.maximum(dxu * dxu + dyu * dyu, dxv * dxv + dyv * dyv)
    lam = jnp.clip(0.5 * jnp.log2(jnp.maximum(rho2, 1e-12)), 0.0, levels - 1.0)
    l0 = jnp.floor(lam).astype(jnp.int32)
    l1 = jnp.minimum(l0 + 1, levels - 1)
    f = (lam - l0)[..., None]
    X = s * su + jnp.take(tex[:, 3], q)
    Y = t * sv + jnp.take(tex[:, 4], q)
    rgb = (
        _bilinear(table, offsets, slot, X, Y, l0, size) * (1 - f) + _bilinear(table, offsets, slot, X, Y, l1, size) * f
    )
    return jnp.where(hit[..., None], rgb * jnp.take(tex[:, 5], q)[..., None], 0.0)


# Compute-bound: compiled at XLA:CPU's full backend optimisation (its default, 3) whatever the
# process-wide XLA_FLAGS say.  At level 0, which the test suite sets for its many
# compile-bound programs, a 30-frame 320x240 sequence took 31 s to render instead of 6 s.
@functools.partial(
    jax.jit,
    static_argnames=("height", "width", "ss", "size", "levels"),
    compiler_options={"xla_backend_optimization_level": 3},
)
def _render(forms, tex, n_active, w_near, table, offsets, *, height, width, ss, size, levels):
    uc = jnp.arange(width, dtype=jnp.float32)[None]
    vc = jnp.arange(height, dtype=jnp.float32)[:, None]

    # One full-resolution pass per sub-sample offset keeps every intermediate cache-sized, which on
    # CPU is several times faster than one pass over the (ss*H, ss*W) grid.
    def sub(k, acc):
        du = ((k % ss).astype(jnp.float32) + 0.5) / ss - 0.5
        dv = ((k // ss).astype(jnp.float32) + 0.5) / ss - 0.5
        return acc + _shade(forms, tex, n_active, w_near, table, offsets, uc + du, vc + dv, 1.0 / ss, size, levels)

    rgb = lax.fori_loop(0, ss * ss, sub, jnp.zeros((height, width, 3), jnp.float32)) / (ss * ss)
    bwc, bic = _nearest_hit(forms, n_active, uc, vc, w_near)
    depth = jnp.where(bic >= 0, 1.0 / jnp.where(bic >= 0, bwc, 1.0), 0.0)
    return rgb, depth


class Renderer:
    """Renders one scene from any pose; the texture atlas is built once per scene."""

    def __init__(self, scene: Scene, cfg: RenderConfig):
        self.scene, self.cfg = scene, cfg
        self.atlas: Atlas = build_atlas(list(scene.textures), scene.textures[0].shape[0])
        self._table = jnp.asarray(self.atlas.table)
        self._offsets = jnp.asarray(self.atlas.offsets)

    def render(
        self, K: Float[np.ndarray, "3 3"], T_world_cam: Float[np.ndarray, "4 4"]
    ) -> tuple[Float[np.ndarray, "H W 3"], Float[np.ndarray, "H W"]]:
        """Colour ``(H, W, 3)`` float32 in [0, 255] (not yet quantised) and z-depth ``(H, W)`` float32."""
        rgb, depth = self.render_device(K, T_world_cam)
        return np.asarray(rgb), np.asarray(depth)

    def render_device(self, K: Float[np.ndarray, "3 3"], T_world_cam: Float[np.ndarray, "4 4"]):
        """As :meth:`render`, but returns JAX arrays (no host copy; lets callers chain jitted steps)."""
        cfg = self.cfg
        T_cam_world = invert_pose(np.asarray(T_world_cam, np.float64))
        forms, tex = quad_forms(self.scene, K, T_cam_world, cfg.width, cfg.height, cfg.near)
        n = len(forms)
        if n > cfg.max_quads:
            raise ValueError(f"{n} visible quads exceed RenderConfig.max_quads={cfg.max_quads}")
        pf = np.zeros((cfg.max_quads, 9), np.float32)
        pt = np.zeros((cfg.max_quads, 6), np.float32)
        pf[:n], pt[:n] = forms, tex
        rgb, depth = _render(
            jnp.asarray(pf),
            jnp.asarray(pt),
            jnp.int32(n),
            jnp.float32(1.0 / cfg.near),
            self._table,
            self._offsets,
            height=cfg.height,
            width=cfg.width,
            ss=cfg.supersample,
            size=self.atlas.size,
            levels=self.atlas.levels,
        )
        return rgb, depth
