"""Tracking on the held-out sequences and the numbers every row reports.

Protocol (as ``kltnet_jax.eval.metrics``): each eval sequence is cut to the same number of frames;
the GT features detected in its frame 0 that stay visible in every one of those frames are
tracked from their frame-0 positions; frame 0 is not scored; a lost track is a miss from then on.

KLTNet rows share one frozen CoarseFlowNet, so its flows for each eval sequence are computed once
and cached (``<out>/cache/eval_flow``); :func:`kltnet_track` then runs the same recurrence and the
same validity rule as ``Tracker.track`` on them, without the tracker's half-resolution LK level
(``TrackerConfig(coarse_lk=False)``: the rows are the paper's recurrence; ``tests/experiments``
checks the two agree).
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from kltnet_jax import TrackResult
from kltnet_jax.eval import baselines, metrics, proxy
from kltnet_jax.io import cached_array, jsonable
from kltnet_jax.models import RefinerConfig, TriPatchRefiner, refine_sequence
from kltnet_jax.ops import to_gray
from kltnet_jax.pretrained import FlowPredictor
from kltnet_jax.tracker import TrackerConfig, observation_valid

from .configs import EvalConfig, Row


@dataclasses.dataclass(frozen=True)
class EvalSequence:
    """One held-out sequence cut to the evaluation window, with its evaluated tracks only."""

    name: str
    frames: np.ndarray
    """``(T, H, W, 3) uint8``."""
    gt: np.ndarray
    """``(T, P, 2)`` GT positions of the evaluated tracks."""
    points_world: np.ndarray
    """``(P, 3)`` their 3-D points."""
    K: np.ndarray
    T_world_cam: np.ndarray
    """``(T, 4, 4)``."""


def load_eval_sequences(root: Path, cfg: EvalConfig) -> list[EvalSequence]:
    """The evaluation window of every selected sequence (sequences without any track visible
    through the whole window are left out: they have nothing to score)."""
    import data_gen

    ds = data_gen.Dataset(root)
    n = len(ds) if cfg.sequences is None else min(cfg.sequences, len(ds))
    if n == 0:
        raise ValueError(f"{root} holds no sequences")
    lengths = [ds.tracks(i).tracks.shape[0] for i in range(n)]
    T = min(lengths) if cfg.frames is None else min(cfg.frames, min(lengths))
    if T < cfg.n_intervals + 1:
        raise ValueError(f"evaluation needs at least {cfg.n_intervals + 1} frames, got {T}")
    out = []
    for i in range(n):
        tr = ds.tracks(i)
        keep = metrics.evaluated_tracks(tr.visible[:T])
        if not keep.any():
            continue
        seq = ds.sequence(i)
        out.append(
            EvalSequence(
                ds.names[i],
                seq.frames[:T],
                tr.tracks[:T, keep].astype(np.float32),
                np.asarray(tr.points_world)[keep],
                seq.K,
                seq.T_world_cam[:T],
            )
        )
    if not out:
        raise ValueError(f"no sequence of {root} has a track visible in all of its first {T} frames")
    return out


class EvalFlows:
    """CoarseFlowNet's 1/4-resolution flows (1/4-resolution pixels) of each eval sequence, on disk,
    keyed by the flow weights' id."""

    def __init__(self, flow: FlowPredictor, flow_id: str, root: Path):
        self.flow = flow
        self.dir = Path(root) / flow_id
        self.dir.mkdir(parents=True, exist_ok=True)

    def __call__(self, seq: EvalSequence) -> np.ndarray:
        def compute() -> np.ndarray:
            grays = to_gray(seq.frames)
            return np.stack([np.asarray(self.flow.pair_flow(grays[j], grays[j + 1])) for j in range(len(grays) - 1)])

        return cached_array(self.dir / f"{seq.name}_{len(seq.frames)}.npy", compute)


@functools.cache
def _refine_fn(config: RefinerConfig):
    # One compile per refiner architecture, shared by every row that has it.
    model = TriPatchRefiner(config)
    return jax.jit(
        lambda params, grays, flows, p0: refine_sequence(
            lambda *a: model.apply(params, *a), grays, flows, p0, patch_size=config.patch_size
        )
    )


def kltnet_track(
    model: TriPatchRefiner,
    params,
    median_scale: float,
    frames: np.ndarray,
    flows: np.ndarray,
    points0: np.ndarray,
    tracker: TrackerConfig = TrackerConfig(),
) -> TrackResult:
    """``Tracker.track`` on precomputed flows: same recurrence (``models.refine_step``), validity
    (``tracker.observation_valid``, lost for good) and weights divided by the median scale."""
    T, P = len(frames), len(points0)
    tracks = np.zeros((T, P, 2), np.float32)
    valid = np.zeros((T, P), bool)
    weights = np.broadcast_to(np.eye(2, dtype=np.float32), (T, P, 2, 2)).copy()
    tracks[0], valid[0] = points0, True
    if T > 1 and P > 0:
        u = _refine_fn(model.config)(params, to_gray(frames), jnp.asarray(flows), jnp.asarray(points0, jnp.float32))
        ok = np.asarray(observation_valid(u, median_scale, tracker.min_scale))
        tracks[1:] = np.asarray(u.positions)
        valid[1:] = np.cumprod(ok, axis=0).astype(bool)
        weights[1:] = np.asarray(u.W) / median_scale
    return TrackResult(tracks=tracks, valid=valid, weights=weights)


def track_sequence(
    row: Row, seq: EvalSequence, *, flow: FlowPredictor, flows: EvalFlows, refiner=None, tracker=TrackerConfig()
) -> TrackResult:
    """Tracks of ``seq``'s evaluated features by ``row``'s method (``refiner``: ``(model, params,
    median_scale)`` of a kltnet row)."""
    p0 = seq.gt[0]
    if row.method == "klt":
        return baselines.klt_track(seq.frames, p0)
    if row.method == "klt_fb":
        return baselines.klt_track(seq.frames, p0, forward_backward=True)
    if row.method == "dis":
        return baselines.dense_flow_track(seq.frames, p0)
    if row.method == "coarse":
        return baselines.coarse_track(flow, seq.frames, p0)
    if row.method == "kltnet":
        model, params, med = refiner
        return kltnet_track(model, params, med, seq.frames, flows(seq), p0, tracker)
    raise ValueError(f"unknown method {row.method!r}")


def evaluate(
    row: Row, seqs: list[EvalSequence], results: list[TrackResult], cfg: EvalConfig
) -> tuple[dict, np.ndarray]:
    """The metrics of one row over all sequences, and its ``(T-1, P_total)`` error matrix.

    Returns ``(metrics, errors)``; ``metrics`` holds ``"tracking"`` (``metrics.summarize`` keys
    over all sequences together, plus ``"precision_curve"``, ``"temporal"`` and ``"survival"``
    curves), ``"triangulation"`` and ``"pnp"`` (``proxy.summarize_errors`` keys).  With
    ``row.max_tracks`` only the proxy uses the first that many tracks of each sequence.
    """
    errs, pred, pred_valid, gt = [], [], [], []
    tri, pnp = [], []
    for seq, res in zip(seqs, results):
        P = seq.gt.shape[1]
        vis = np.ones((len(seq.frames), P), bool)
        errs.append(metrics.tracking_errors(res.tracks, res.valid, seq.gt, vis))
        pred.append(res.tracks), pred_valid.append(res.valid), gt.append(seq.gt)
        n = P if row.max_tracks is None else min(P, row.max_tracks)
        args = (res.tracks[:, :n], res.valid[:, :n], res.weights[:, :n], seq.K, seq.T_world_cam, seq.points_world[:n])
        tri.append(proxy.triangulation_errors(*args, reject_scale=cfg.reject_scale))
        pnp.append(proxy.pnp_errors(*args, reject_scale=cfg.reject_scale, min_points=cfg.min_points))
    E = np.concatenate(errs, axis=1)
    pred, pred_valid, gt = (np.concatenate(a, axis=1) for a in (pred, pred_valid, gt))
    vis = np.ones(pred_valid.shape, bool)
    tracking = metrics.summarize(pred, pred_valid, gt, vis)
    tracking["precision_curve"] = jsonable(metrics.precision_curve(E))
    tracking["temporal"] = jsonable(metrics.temporal_errors(E, cfg.n_intervals))
    tracking["survival"] = metrics.survival(pred_valid, vis).tolist()
    out = {
        "tracking": tracking,
        "triangulation": proxy.summarize_errors(
            proxy.concat_errors(tri), [f"{v}/{q}" for v in proxy.VARIANTS for q in ("err", "rel_err")]
        ),
        "pnp": proxy.summarize_errors(
            proxy.concat_errors(pnp), [f"{v}/{q}" for v in proxy.VARIANTS for q in ("rot_deg", "trans")]
        ),
    }
    return out, E
