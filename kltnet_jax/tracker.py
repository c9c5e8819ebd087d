"""The KLTNet tracker: offline ``track(frames, points0)`` and the online ``init``/``step`` API a VIO
front end calls.

Conventions: frames are ``uint8`` ``(H, W)`` or ``(H, W, 3)`` RGB (``uint16`` frames are scaled to 8 bits,
``round(v / 257)``); positions are ``(x, y)`` pixels
with pixel centres at integers.  The confidence weights returned are the refiner's W (for
residuals in normalised image coordinates, as learned through triangulation) divided by the
median scale measured on the training set, so ``trace(W) ~ 1`` for a typical observation of the
anisotropic model.  A track is dropped when it comes within 1 px of the image edge (VINS-Mono's
``inBorder``; patches that reach past the edge read the replicated border, and the LK readout
compares real pixels only) or its normalised scale falls below ``TrackerConfig.min_scale``; the online tracker
refills free slots with new GFTT
features away from existing tracks (a min-distance mask, as VINS-Mono does).
"""

from __future__ import annotations

import dataclasses
import warnings
from pathlib import Path
from typing import Any, NamedTuple

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from kltnet_jax._malloc import tune_malloc
from kltnet_jax._track_result import TrackResult
from kltnet_jax.io import scale_to_uint8
from kltnet_jax.models import CoarseOnlyRefiner, TriPatchRefiner, Unrolled, refine_step
from kltnet_jax.ops import extract_patches, patch_mask, to_gray
from kltnet_jax.pretrained import (
    SHIPPED,
    FlowPredictor,
    load_coarse_flow,
    load_refiner,
    pad_to_multiple,
    pretrained_refiner,
)


@dataclasses.dataclass(frozen=True)
class TrackerConfig:
    """Online/offline tracking settings."""

    capacity: int = 150
    """Track slots (VINS-Mono's MAX_CNT); one compiled step serves every frame."""
    min_distance: int = 30
    """Minimum pixel distance between features at (re)detection (VINS-Mono's MIN_DIST)."""
    quality_level: float = 0.01
    """GFTT quality level (VINS-Mono: 0.01)."""
    min_scale: float = 0.05
    """Drop an observation whose scale s divided by the training median is below this."""
    redetect: bool = True
    """Online: fill free slots with new features each frame."""
    coarse_lk: bool = True
    """Move each coarse position by a half-resolution LK against the previous frame before the
    refiner (``kltnet_jax.models.half_resolution_lk``): doubles the readout's reach for a coarse
    flow several pixels off.  Chosen on held-out numbers (docs/RESULTS.md): level or up to +0.7
    points within 1 px on the held-out synthetic sets (seed 7) and mean VIO ATE over the nine
    synthetic sequences 2.65 cm against 2.82 without (lower on 6 of 9)."""
    detect_border: int | None = None
    """GFTT detects features at least this many px inside the image; None (default): where the
    reference patch X0 is whole, half the patch + 1 (16 px for 31x31).  A track is kept to 1 px
    (``kltnet_jax.ops.BORDER_PX``, VINS-Mono's rule) whatever this is; 1 detects as VINS-Mono
    does.  Why not 1 by default: tracks born within 15 px of the edge, with a partly replicated
    X0, were less accurate (46% vs 61% of observations within 1 px, median 1.16 vs 0.64 px, on the
    synthetic VIO sequence vio/seq_00001) and took its VIO ATE from 0.97 to 2.14 cm; with 16 the
    mean over the nine synthetic VIO sequences was 2.82 cm against 3.06 (docs/RESULTS.md)."""


_SLOT_BUCKET = 32
"""Offline tracking pads its points to a multiple of this many slots (one compilation serves
sequences whose feature counts differ a little)."""


def observation_valid(u: Unrolled, median_scale: float, min_scale: float) -> jax.Array:
    """Whether each observation of a step (or of a whole unrolled sequence) is kept: the previous,
    coarse and refined positions at least 1 px inside their images (VINS-Mono's ``inBorder``:
    ``kltnet_jax.ops.in_border``), and the normalised scale ``s / median_scale`` at least ``min_scale``.  A track
    that fails once is lost
    for good (the tracker ANDs this into its ``alive`` mask)."""
    return u.patch_valid & u.refined_inside & (u.scale / median_scale >= min_scale)


def detect_features(
    gray_u8: np.ndarray,
    existing: np.ndarray,
    n: int,
    *,
    min_distance: int = 30,
    quality_level: float = 0.01,
    margin: int = 0,
) -> np.ndarray:
    """Up to ``n`` GFTT features ``(M, 2)`` at least ``min_distance`` px from the ``existing``
    points ``(K, 2)`` and ``margin`` px from the border (VINS-Mono's refill: a mask of discs)."""
    if n <= 0:
        return np.zeros((0, 2), np.float32)
    H, W = gray_u8.shape
    mask = np.full((H, W), 255, np.uint8)
    if margin > 0:
        mask[:margin], mask[-margin:], mask[:, :margin], mask[:, -margin:] = 0, 0, 0, 0
    # np.rint rounds half to even, as round() did; one array op instead of two calls per point.
    for x, y in np.rint(np.asarray(existing, np.float64)).astype(np.int64).tolist():
        cv2.circle(mask, (x, y), min_distance, 0, -1)
    pts = cv2.goodFeaturesToTrack(gray_u8, n, quality_level, min_distance, mask=mask)
    return np.zeros((0, 2), np.float32) if pts is None else pts.reshape(-1, 2).astype(np.float32)


def _check_frames(frames: np.ndarray, single: bool = False) -> np.ndarray:
    frames = scale_to_uint8(frames, "frames")  # 16-bit cameras and TUM-VI exports: to 8 bits
    nd = frames.ndim - (0 if single else 1)
    if nd not in (2, 3) or (nd == 3 and frames.shape[-1] != 3):
        want = "(H, W) or (H, W, 3)" if single else "(T, H, W) or (T, H, W, 3)"
        raise ValueError(f"frames must be {want}, got {frames.shape}")
    return frames


class TrackerState(NamedTuple):
    """Everything the online tracker carries between frames (device arrays, fixed capacity)."""

    gray: jax.Array  # (H, W) float32 previous frame
    feat: jax.Array  # CoarseFlowNet features of the previous frame
    hidden: jax.Array  # its context (initial hidden state)
    ctx: jax.Array  # its context features
    positions: jax.Array  # (C, 2)
    prev_positions: jax.Array  # (C, 2) p_{j-2} for the motion prior
    x0: jax.Array  # (C, r, r) reference patches, fixed at birth
    origin: jax.Array  # (C, 2) birth positions (where X0 was cut: its real-pixel mask)
    alive: jax.Array  # (C,) bool
    ids: jax.Array  # (C,) int32, -1 for an empty slot
    next_id: int  # host-side bookkeeping: never passed to the compiled step
    frame_index: int

    @property
    def device_arrays(self) -> tuple[jax.Array, ...]:
        """The fields the compiled per-frame step reads (all but the host-side counters)."""
        return tuple(self[:10])

    @classmethod
    def from_device_arrays(cls, arrays: tuple[jax.Array, ...], next_id: int, frame_index: int) -> TrackerState:
        """The state whose :attr:`device_arrays` are ``arrays``, with the host-side counters."""
        gray, feat, hidden, ctx, positions, prev_positions, x0, origin, alive, ids = arrays
        return cls(gray, feat, hidden, ctx, positions, prev_positions, x0, origin, alive, ids, next_id, frame_index)


class TrackerOutput(NamedTuple):
    """Per-slot outputs of one frame (``C`` = capacity)."""

    ids: np.ndarray  # (C,) int32; -1 for empty slots
    positions: np.ndarray  # (C, 2) float32
    weights: np.ndarray  # (C, 2, 2) normalised W
    valid: np.ndarray  # (C,) bool
    new: np.ndarray  # (C,) bool: born in this frame (position is the detection)


class Tracker:
    """KLTNet: frozen CoarseFlowNet + TriPatchRefiner."""

    def __init__(
        self,
        flow: FlowPredictor,
        refiner: TriPatchRefiner | CoarseOnlyRefiner,
        refiner_params: Any,
        median_scale: float = 1.0,
        config: TrackerConfig = TrackerConfig(),
    ):
        # Per-frame temporaries from glibc's heap, not fresh pages (kltnet_jax._malloc): online at
        # 150 tracks 16.5-24.3 -> 11.8-16.6 ms/frame on a 2-core AVX-512 machine.
        tune_malloc()
        self.flow = flow
        self.refiner = refiner
        # On the device once: host (NumPy) parameters would be copied again at every frame.
        self.refiner_params = jax.device_put(refiner_params)
        self.config = config
        self.median_scale = median_scale
        self._build()

    @property
    def median_scale(self) -> float:
        """The refiner's median predicted scale: W is divided by it, and an observation whose
        ``s / median_scale`` falls below ``config.min_scale`` is dropped."""
        return self._median_scale

    @median_scale.setter
    def median_scale(self, value: float) -> None:
        # An argument of the compiled step, not a constant inside it: trackers that differ only in
        # it (another refiner's weights, a test's scale) run the same program.
        self._median_scale = float(value)
        self._scales = jax.device_put(np.array([self._median_scale, self.config.min_scale], np.float32))

    @classmethod
    def pretrained(cls, refiner: str = "refiner", config: TrackerConfig = TrackerConfig()) -> "Tracker":
        """The weights shipped in the package (no download).  ``refiner`` (see
        ``kltnet_jax.pretrained.PRETRAINED_REFINERS``): ``"refiner"`` (the paper's anisotropic,
        triangulation-supervised R6 weights with the Lucas-Kanade readout, the default),
        ``"refiner_paper"`` (the same weights with the paper's single-shot readout),
        ``"refiner_fixed"`` / ``"refiner_fixed_paper"`` (R2, W = I, with either readout), the
        Hessian-W variants ``"refiner[_fixed]_hessian[_w]"``, and ``"coarse_lk"`` (no learned
        part: the shipped readout on the coarse flow, :meth:`coarse_lk`)."""
        if refiner == "coarse_lk":
            return cls.coarse_lk(None, config)
        path, overrides = pretrained_refiner(refiner)
        return cls.from_files(None, path, config, refiner_overrides=overrides or None)

    @classmethod
    def coarse_only(cls, flow_path=None, config: TrackerConfig = TrackerConfig()) -> "Tracker":
        """CoarseFlowNet alone (the paper's R1): coarse positions, W = I, the same track management;
        no half-resolution LK level (``config.coarse_lk`` is set False: R1 is the flow alone)."""
        flow_path = Path(flow_path or SHIPPED["coarse_flow"])
        fmodel, fparams, _ = load_coarse_flow(flow_path)
        config = dataclasses.replace(config, coarse_lk=False)
        return cls(FlowPredictor(fmodel, fparams), CoarseOnlyRefiner(), {}, 1.0, config)

    @classmethod
    def coarse_lk(cls, flow_path=None, config: TrackerConfig = TrackerConfig()) -> "Tracker":
        """The shipped tracker without its learned parts: CoarseFlowNet, the half-resolution LK
        level (``config.coarse_lk`` as given) and the shipped Lucas-Kanade readout (the default
        refiner's readout fields) from the coarse position, W = I.  ``Tracker.pretrained("coarse_lk")``."""
        flow_path = Path(flow_path or SHIPPED["coarse_flow"])
        fmodel, fparams, _ = load_coarse_flow(flow_path)
        path, overrides = pretrained_refiner("refiner")
        shipped, _, _ = load_refiner(path, overrides)
        readout = dataclasses.replace(shipped.config, weights="none")
        return cls(FlowPredictor(fmodel, fparams), CoarseOnlyRefiner(readout), {}, 1.0, config)

    @classmethod
    def from_files(
        cls,
        flow_path,
        refiner_path,
        config: TrackerConfig = TrackerConfig(),
        refiner_overrides: dict | None = None,
    ) -> "Tracker":
        """Exported weights (None = the shipped file).  Warns when the refiner's metadata names
        other coarse-flow weights than ``flow_path``: a refiner learns the error distribution of
        the coarse flow it was trained on, and its measured accuracy holds only with that flow.
        ``refiner_overrides`` changes the refiner's parameter-free readout fields
        (``kltnet_jax.pretrained.READOUT_FIELDS``, e.g. ``{"lk_iterations": 5}``)."""
        flow_path = Path(flow_path or SHIPPED["coarse_flow"])
        fmodel, fparams, flow_meta = load_coarse_flow(flow_path)
        flow = FlowPredictor(fmodel, fparams)
        model, params, meta = load_refiner(refiner_path, refiner_overrides)
        want, have = meta.get("flow_weights_sha256"), flow_meta.get("sha256")
        if want and have and want != have:
            warnings.warn(
                f"refiner {refiner_path or SHIPPED['refiner']} was trained on coarse-flow weights with "
                f"SHA-256 {want[:12]}..., not on {flow_path} ({have[:12]}...)",
                stacklevel=2,
            )
        return cls(flow, model, params, meta.get("median_scale", 1.0), config)

    @property
    def patch_size(self) -> int:
        return self.refiner.config.patch_size

    @property
    def detect_border(self) -> int:
        """How far inside the image new features are detected (``TrackerConfig.detect_border``)."""
        b = self.config.detect_border
        return (self.patch_size - 1) // 2 + 1 if b is None else int(b)

    # -----------------------------------------------------------------------------------------
    # compiled pieces

    def _build(self):
        flow, model, r = self.flow, self.refiner, self.patch_size
        fmodel = flow.model
        stride, downsample = fmodel.config.stride, fmodel.config.downsample

        def encode_ctx(params, gray):
            padded = pad_to_multiple(gray, stride)[None]
            feat = fmodel.apply(params, padded, method=type(fmodel).encode)
            hidden, ctx = fmodel.apply(params, padded, method=type(fmodel).context)
            return feat, hidden, ctx

        def step(fp, rp, arrays: tuple[jax.Array, ...], frame_u8, scales):
            # The one per-frame step of both APIs: ``track`` runs it in a loop without redetection,
            # so online and offline tracking are the same computation, compiled once per
            # (image size, capacity) for any sequence length.
            state = TrackerState.from_device_arrays(arrays, next_id=0, frame_index=0)
            gray = to_gray(frame_u8)
            f1, h1, c1 = encode_ctx(fp, gray)
            out = fmodel.apply(fp, state.feat, f1, state.hidden, state.ctx, upsample="last", method=type(fmodel).decode)
            H, W = gray.shape
            u = refine_step(
                lambda *a: model.apply(rp, *a),
                state.x0[None],
                state.positions[None],
                state.prev_positions[None],
                state.gray[None],
                gray[None],
                out.flows[-1],
                patch_size=r,
                flow_scale=downsample,
                x0_mask=patch_mask(state.origin, H, W, r)[None],
                coarse_lk=self.config.coarse_lk,
            )
            u = jax.tree.map(lambda a: a[0], u)
            med, min_scale = scales[0], scales[1]
            alive = state.alive & observation_valid(u, med, min_scale)
            # Slots that died this frame lose their id before anything is born in them.
            ids = jnp.where(alive, state.ids, -1)
            return (gray, f1, h1, c1, u.positions, state.positions, state.x0, state.origin, alive, ids), u.W / med

        self._step = jax.jit(step)

        def spawn(gray, x0, origin, positions, prev_positions, alive, new_pos, new_mask):
            x0_new, _ = extract_patches(gray, new_pos, r)
            m = new_mask
            return (
                jnp.where(m[:, None, None], x0_new, x0),
                jnp.where(m[:, None], new_pos, origin),
                jnp.where(m[:, None], new_pos, positions),
                jnp.where(m[:, None], new_pos, prev_positions),
                alive | m,
            )

        self._spawn = jax.jit(spawn)
        self._encode = jax.jit(encode_ctx)
        self._fparams = jax.device_put(flow.params)

    def _empty_state(self, frame: np.ndarray, capacity: int) -> TrackerState:
        gray = to_gray(jax.device_put(frame))  # a device array, like every later state.gray (one jit cache entry)
        feat, hidden, ctx = self._encode(self._fparams, gray)
        C, r = capacity, self.patch_size
        return TrackerState(
            gray,
            feat,
            hidden,
            ctx,
            jnp.zeros((C, 2), jnp.float32),
            jnp.zeros((C, 2), jnp.float32),
            jnp.zeros((C, r, r), jnp.float32),
            jnp.zeros((C, 2), jnp.float32),
            jnp.zeros((C,), bool),
            jnp.full((C,), -1, jnp.int32),
            0,
            0,
        )

    # -----------------------------------------------------------------------------------------
    # offline

    def track(self, frames: np.ndarray, points0: np.ndarray) -> TrackResult:
        """Track ``points0 (P, 2)`` through ``frames (T, H, W[, 3]) uint8`` without redetection.

        Runs the online per-frame step in a loop: the same tracks as ``init``/``step`` with
        redetection off, one compilation per image size and ``ceil(P / 32)`` (the points are padded
        to a multiple of 32 slots), whatever ``T``."""
        frames = _check_frames(frames)
        points0 = np.asarray(points0, np.float32)
        if points0.ndim != 2 or points0.shape[1] != 2:
            raise ValueError(f"points0 must be (P, 2), got {points0.shape}")
        T, H, W = frames.shape[:3]
        if (
            not np.all(np.isfinite(points0))
            or np.any(points0 < 0)
            or np.any(points0[:, 0] > W - 1)
            or np.any(points0[:, 1] > H - 1)
        ):
            raise ValueError(f"points0 must be finite and inside the {W}x{H} image")
        P = len(points0)
        tracks = np.zeros((T, P, 2), np.float32)
        valid = np.zeros((T, P), bool)
        weights = np.broadcast_to(np.eye(2, dtype=np.float32), (T, P, 2, 2)).copy()
        tracks[0], valid[0] = points0, True
        if T > 1 and P > 0:
            C = -(-P // _SLOT_BUCKET) * _SLOT_BUCKET
            state = self._empty_state(frames[0], C)
            pos0 = np.full((C, 2), [(W - 1) / 2, (H - 1) / 2], np.float32)  # padding slots: never alive
            pos0[:P] = points0
            mask = np.arange(C) < P
            x0, origin, pos, prev, alive = self._spawn(
                state.gray,
                state.x0,
                state.origin,
                state.positions,
                state.prev_positions,
                state.alive,
                *jax.device_put((pos0, mask)),
            )
            arrays = state._replace(x0=x0, origin=origin, positions=pos, prev_positions=prev, alive=alive).device_arrays
            outs = []
            for frame in frames[1:]:  # dispatched asynchronously: one fetch at the end
                arrays, Wn = self._step(self._fparams, self.refiner_params, arrays, jax.device_put(frame), self._scales)
                st = TrackerState.from_device_arrays(arrays, next_id=0, frame_index=0)
                outs.append((st.positions, st.alive, Wn))
            pos, ok, Wn = (np.stack(x)[:, :P] for x in zip(*jax.device_get(outs)))
            tracks[1:], valid[1:], weights[1:] = pos, ok, Wn
        return TrackResult(tracks=tracks, valid=valid, weights=weights)

    # -----------------------------------------------------------------------------------------
    # online

    def _detect(self, gray_u8: np.ndarray, positions: np.ndarray, alive: np.ndarray, n: int) -> np.ndarray:
        return detect_features(
            gray_u8,
            positions[alive],
            n,
            min_distance=self.config.min_distance,
            quality_level=self.config.quality_level,
            margin=self.detect_border,
        )

    def _fill(
        self, state: TrackerState, host: dict[str, np.ndarray], frame_u8: np.ndarray
    ) -> tuple[TrackerState, dict[str, np.ndarray], np.ndarray]:
        """Detect features in the free slots (GFTT on the host) and start them on the device.

        ``host`` holds this frame's ``alive``, ``positions`` and ``ids`` already fetched; updated
        copies come back with the state, so the caller's outputs need no second device-to-host copy."""
        alive, positions, ids = host["alive"].copy(), host["positions"].copy(), host["ids"].copy()
        gray_u8 = to_gray(frame_u8, "uint8")
        free = np.flatnonzero(~alive)
        pts = self._detect(gray_u8, positions, alive, len(free))
        C = self.config.capacity
        new_mask = np.zeros(C, bool)
        new_pos = np.zeros((C, 2), np.float32)
        slots = free[: len(pts)]
        new_mask[slots] = True
        new_pos[slots] = pts[: len(slots)]
        ids[slots] = state.next_id + np.arange(len(slots), dtype=np.int32)
        positions[slots], alive[slots] = new_pos[slots], True
        if len(slots) == 0:  # nothing to start: the device state stays as it is (saves a call per frame)
            return state, {"alive": alive, "positions": positions, "ids": ids}, new_mask
        new_pos_d, new_mask_d, ids_d = jax.device_put((new_pos, new_mask, ids))
        x0, origin, pos, prev, alive_j = self._spawn(
            state.gray,
            state.x0,
            state.origin,
            state.positions,
            state.prev_positions,
            state.alive,
            new_pos_d,
            new_mask_d,
        )
        state = state._replace(
            x0=x0,
            origin=origin,
            positions=pos,
            prev_positions=prev,
            alive=alive_j,
            ids=ids_d,
            next_id=state.next_id + len(slots),
        )
        return state, {"alive": alive, "positions": positions, "ids": ids}, new_mask

    @staticmethod
    def _check_online_frame(state: TrackerState, frame) -> np.ndarray:
        frame = _check_frames(frame, single=True)
        H, W = state.gray.shape
        if frame.shape[:2] != (H, W):
            raise ValueError(f"frame size {frame.shape[1]}x{frame.shape[0]} differs from the sequence's {W}x{H}")
        return frame

    def _output(self, host: dict[str, np.ndarray], W: np.ndarray, new: np.ndarray) -> TrackerOutput:
        valid = host["alive"]
        ids = np.where(valid, host["ids"], -1).astype(np.int32)
        return TrackerOutput(ids, host["positions"], W, valid, new & valid)

    def init(self, frame: np.ndarray) -> tuple[TrackerState, TrackerOutput]:
        """Start a sequence on its first frame: detect up to ``capacity`` features."""
        frame = _check_frames(frame, single=True)
        C = self.config.capacity
        state = self._empty_state(frame, C)
        host = {"alive": np.zeros(C, bool), "positions": np.zeros((C, 2), np.float32), "ids": np.full(C, -1, np.int32)}
        state, host, new = self._fill(state, host, frame)
        W = np.broadcast_to(np.eye(2, dtype=np.float32), (C, 2, 2))
        return state, self._output(host, W, new)

    def step(self, state: TrackerState, frame: np.ndarray) -> tuple[TrackerState, TrackerOutput]:
        """Track every live slot into ``frame``; then (if enabled) refill free slots."""
        frame = self._check_online_frame(state, frame)
        # The only transfers of a frame: the image in, one fetch of the per-slot outputs (which
        # redetection needs on the host anyway), and the new detections back in.
        arrays, W = self._step(
            self._fparams, self.refiner_params, state.device_arrays, jax.device_put(frame), self._scales
        )
        state = TrackerState.from_device_arrays(arrays, next_id=state.next_id, frame_index=state.frame_index + 1)
        alive, positions, ids, W = jax.device_get((state.alive, state.positions, state.ids, W))
        host = {"alive": alive, "positions": positions, "ids": ids}
        new = np.zeros(self.config.capacity, bool)
        if self.config.redetect:
            state, host, new = self._fill(state, host, frame)
        W = np.where(new[:, None, None], np.eye(2, dtype=np.float32), W)
        return state, self._output(host, W, new)
