"""Procedural scenes made of textured rectangles ("quads"): a room or corridor, panels and boxes.

A quad is ``origin + s * edge_u + t * edge_v`` for ``s, t`` in [0, 1] with orthogonal edges; its
normal ``edge_u x edge_v`` points to the visible side of one-sided quads (walls face inwards, box
faces outwards); panels are two-sided.  World frame z up, metres.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from kltnet_jax.geometry import rotation_from_axis_angle

from . import textures as tx
from .config import SceneConfig


@dataclasses.dataclass(frozen=True)
class Scene:
    """Quads with texture assignments, plus the textures themselves."""

    origin: np.ndarray
    """``(Q, 3)`` float64 corner of each quad."""
    edge_u: np.ndarray
    """``(Q, 3)`` float64 first edge (texture s direction)."""
    edge_v: np.ndarray
    """``(Q, 3)`` float64 second edge, orthogonal to ``edge_u``."""
    two_sided: np.ndarray
    """``(Q,)`` bool; one-sided quads are seen only from the side their normal points to."""
    slot: np.ndarray
    """``(Q,)`` int32 texture slot."""
    tiles: np.ndarray
    """``(Q, 2)`` float64 texture repetitions along (u, v) (mirrored repeat)."""
    tex_offset: np.ndarray
    """``(Q, 2)`` float64 texel offset of the texture origin."""
    shade: np.ndarray
    """``(Q,)`` float64 constant brightness factor (stands in for lighting; fixed per quad)."""
    textures: tuple[np.ndarray, ...]
    """``(S, S, 3)`` uint8 texture per slot."""

    @property
    def normal(self) -> np.ndarray:
        n = np.cross(self.edge_u, self.edge_v)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)


@dataclasses.dataclass
class _Builder:
    period: float
    """Mirrored-repeat period of the textures in texels (2 x texture size)."""
    quads: list[tuple] = dataclasses.field(default_factory=list)

    def add(self, o, eu, ev, two_sided, slot, tile, rng, shade=None):
        tiles = (np.linalg.norm(eu) / tile, np.linalg.norm(ev) / tile) if tile else (1.0, 1.0)
        off = rng.uniform(0, self.period, 2) if tile else np.zeros(2)
        sh = rng.uniform(0.65, 1.1) if shade is None else shade
        self.quads.append(
            (np.asarray(o, float), np.asarray(eu, float), np.asarray(ev, float), two_sided, slot, tiles, off, sh)
        )


def box_faces(lo: np.ndarray, hi: np.ndarray, inward: bool) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Six ``(origin, edge_u, edge_v)`` faces of an axis-aligned box, normals in- or outward."""
    faces = []
    ext = hi - lo
    for a, b, c in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
        eb, ec = np.eye(3)[b] * ext[b], np.eye(3)[c] * ext[c]
        for side in (0, 1):
            o = lo.copy()
            o[a] = hi[a] if side else lo[a]
            plus = (side == 1) != inward  # outward normal at the max side is +e_a
            faces.append((o, eb, ec) if plus else (o, ec, eb))
    return faces


def _dist_to_quad(p: np.ndarray, o: np.ndarray, eu: np.ndarray, ev: np.ndarray) -> np.ndarray:
    """Euclidean distance of points ``p (N, 3)`` to a rectangle."""
    d = p - o
    s = np.clip(d @ eu / (eu @ eu), 0, 1)
    t = np.clip(d @ ev / (ev @ ev), 0, 1)
    return np.linalg.norm(d - s[:, None] * eu - t[:, None] * ev, axis=1)


def enclosure(cfg: SceneConfig, layout: str, rng: np.random.Generator) -> np.ndarray:
    """Extent ``(3,)`` of the room or corridor (the enclosure spans ``[0, extent]``)."""
    if layout == "room":
        return rng.uniform(cfg.room_size_min, cfg.room_size_max)
    if layout == "corridor":
        return np.array(
            [
                rng.uniform(*cfg.corridor_length),
                rng.uniform(*cfg.corridor_width),
                rng.uniform(cfg.room_size_min[2], cfg.room_size_max[2]),
            ]
        )
    raise ValueError(f"unknown layout {layout!r}")


def build_scene(cfg: SceneConfig, extent: np.ndarray, cam_positions: np.ndarray, rng: np.random.Generator) -> Scene:
    """Walls of ``[0, extent]`` plus panels and boxes kept ``cfg.clearance`` away from the camera path."""
    S, n_slots = cfg.texture_size, cfg.texture_slots
    photos = tx.photo_names(cfg.texture_split)
    # Textures get their own stream keyed by the split, so even equal seeds never give a training
    # and an evaluation scene the same procedural texture.
    trng = np.random.default_rng(
        [int(rng.integers(2**63)), {"train": 0, "eval": 1, "train_real": 2}[cfg.texture_split]]
    )
    textures: list[np.ndarray] = []
    if cfg.low_texture:
        n_flat = n_slots // 2
        for _ in range(n_flat):
            textures.append(tx.flat_texture(S, trng, cfg.low_texture_noise))
        for _ in range(n_slots - n_flat):
            textures.append(tx.photo_texture(photos[int(trng.integers(len(photos)))], S, trng))
        surface_slots, poster_slots = np.arange(n_flat), np.arange(n_flat, n_slots)
    else:
        for k in range(n_slots):
            if k % 2 == 0:
                textures.append(tx.photo_texture(photos[int(trng.integers(len(photos)))], S, trng))
            else:
                textures.append(tx.procedural_texture(tx.PROCEDURAL[int(trng.integers(len(tx.PROCEDURAL)))], S, trng))
        surface_slots = poster_slots = np.arange(n_slots)

    def slot() -> int:
        return int(rng.choice(surface_slots))

    def tile() -> float:
        return float(rng.uniform(*cfg.texture_tile))

    b = _Builder(period=2.0 * S)
    walls = box_faces(np.zeros(3), extent, inward=True)
    for o, eu, ev in walls:
        b.add(o, eu, ev, False, slot(), tile(), rng)
    if cfg.low_texture:
        for _ in range(int(rng.integers(cfg.n_posters[0], cfg.n_posters[1] + 1))):
            o, eu, ev = walls[int(rng.choice([0, 1, 2, 3]))]  # the four vertical walls
            n = np.cross(eu, ev)
            n /= np.linalg.norm(n)
            w, h = rng.uniform(0.5, 1.2), rng.uniform(0.5, 1.0)
            uu, vv = eu / np.linalg.norm(eu), ev / np.linalg.norm(ev)
            wu, wv = (w, h) if abs(uu[2]) < 0.5 else (h, w)
            su = rng.uniform(0, max(np.linalg.norm(eu) - wu, 0))
            sv = rng.uniform(0, max(np.linalg.norm(ev) - wv, 0))
            # 1 cm off the wall: no depth ties, and still "on" the wall for parallax purposes.
            po = o + su * uu + sv * vv + 0.01 * n
            b.add(po, wu * uu, wv * vv, False, int(rng.choice(poster_slots)), 0.0, rng)

    def clear(candidate: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> bool:
        return all(_dist_to_quad(cam_positions, *q).min() >= cfg.clearance for q in candidate)

    for _ in range(int(rng.integers(cfg.n_panels[0], cfg.n_panels[1] + 1))):
        for _try in range(30):
            w, h = rng.uniform(*cfg.panel_size, 2)
            R = rotation_from_axis_angle(np.array([0.0, 0.0, rng.uniform(-np.pi, np.pi)]))
            R = R @ rotation_from_axis_angle(np.array([rng.normal(0, 0.15), 0.0, 0.0]))
            eu, ev = R @ np.array([w, 0.0, 0.0]), R @ np.array([0.0, 0.0, h])
            c = rng.uniform([0.3, 0.3, h / 2], extent - np.array([0.3, 0.3, h / 2]))
            o = c - eu / 2 - ev / 2
            if clear([(o, eu, ev)]):
                b.add(o, eu, ev, True, slot(), tile(), rng)
                break
    for _ in range(int(rng.integers(cfg.n_boxes[0], cfg.n_boxes[1] + 1))):
        for _try in range(30):
            size = rng.uniform(*cfg.box_size, 3)
            size[2] = min(size[2], extent[2] - 0.1)
            R = rotation_from_axis_angle(np.array([0.0, 0.0, rng.uniform(-np.pi, np.pi)]))
            base = rng.uniform([0.5, 0.5, 0.0], [extent[0] - 0.5, extent[1] - 0.5, 0.0])
            if rng.random() < 0.3:  # some boxes float (shelves, hanging objects)
                base[2] = rng.uniform(0.2, max(extent[2] - size[2] - 0.1, 0.2))
            faces = [
                (base + R @ (o - np.array([size[0] / 2, size[1] / 2, 0.0])), R @ eu, R @ ev)
                for o, eu, ev in box_faces(np.zeros(3), size, inward=False)
            ]
            if clear(faces):
                s_box, t_box = slot(), tile()
                for o, eu, ev in faces:
                    b.add(o, eu, ev, False, s_box, t_box, rng)
                break
    return _pack(b, textures)


def _pack(b: _Builder, textures: list[np.ndarray]) -> Scene:
    cols = list(zip(*b.quads))
    return Scene(
        origin=np.stack(cols[0]),
        edge_u=np.stack(cols[1]),
        edge_v=np.stack(cols[2]),
        two_sided=np.asarray(cols[3], bool),
        slot=np.asarray(cols[4], np.int32),
        tiles=np.asarray(cols[5], float),
        tex_offset=np.asarray(cols[6], float),
        shade=np.asarray(cols[7], float),
        textures=tuple(textures),
    )


def single_quad_scene(
    origin: np.ndarray,
    edge_u: np.ndarray,
    edge_v: np.ndarray,
    texture: np.ndarray,
    tiles: tuple[float, float] = (1.0, 1.0),
    two_sided: bool = True,
) -> Scene:
    """A one-quad scene (tests, examples): ``texture (S, S, 3)`` uint8 stretched ``tiles`` times."""
    return Scene(
        np.asarray([origin], float),
        np.asarray([edge_u], float),
        np.asarray([edge_v], float),
        np.array([two_sided]),
        np.zeros(1, np.int32),
        np.asarray([tiles], float),
        np.zeros((1, 2)),
        np.ones(1),
        (np.asarray(texture, np.uint8),),
    )


def merge_scenes(*scenes: Scene) -> Scene:
    """Concatenate quads; texture slots of later scenes are renumbered after earlier ones."""
    shift, slots = 0, []
    for s in scenes:
        slots.append(s.slot + shift)
        shift += len(s.textures)
    cat = lambda name: np.concatenate([getattr(s, name) for s in scenes])  # noqa: E731
    return Scene(
        cat("origin"),
        cat("edge_u"),
        cat("edge_v"),
        cat("two_sided"),
        np.concatenate(slots).astype(np.int32),
        cat("tiles"),
        cat("tex_offset"),
        cat("shade"),
        tuple(t for s in scenes for t in s.textures),
    )
