"""Stage 2: train TriPatchRefiner on data_gen sequences with CoarseFlowNet frozen.

For each training sequence of ``seq_len`` frames the KLTNet recurrence runs from the GT features of
frame 0 (:func:`kltnet_jax.models.refine_sequence`, a ``lax.scan`` with ``p_{j-1}`` detached).  The
loss is ``L_offset + lambda * L_weights`` where the weight-supervision strategy (the paper's R2-R6)
chooses the second term:

==============  ===========  ================================================================
strategy        W            second term
==============  ===========  ================================================================
``fixed``       I            none (offset loss only; R2)
``nll_iso``     s I          Gaussian NLL of p_gt with precision W, pixels (R3)
``nll_aniso``   W(s,a,b)     Gaussian NLL of p_gt with precision W, pixels (R4)
``tri_iso``     s I          triangulation loss, normalised coordinates (R5)
``tri_aniso``   W(s,a,b)     triangulation loss, normalised coordinates (R6, the paper's)
==============  ===========  ================================================================

The coarse flows of every training pair are computed once with the frozen CoarseFlowNet and
cached under ``<workdir>/flow_cache`` (they do not depend on the refiner: only where they are
sampled does).
"""

from __future__ import annotations

import dataclasses
import functools
import json
from pathlib import Path
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np

from kltnet_jax import geometry, losses
from kltnet_jax.io import cached_array
from kltnet_jax.models import (
    RefinerConfig,
    TriPatchRefiner,
    Unrolled,
    init_refiner,
    reference_patch,
    refine_sequences,
)
from kltnet_jax.ops import to_gray
from kltnet_jax.train._config import LoopConfig, OptimConfig
from kltnet_jax.train._init import initial_params
from kltnet_jax.train._loop import fit
from kltnet_jax.train._parallel import is_primary
from kltnet_jax.train._precision import ComputeDtype, mixed_apply

Strategy = Literal["fixed", "nll_iso", "nll_aniso", "tri_iso", "tri_aniso"]
WEIGHTS_OF: dict[str, str] = {
    "fixed": "none",
    "nll_iso": "isotropic",
    "nll_aniso": "anisotropic",
    "tri_iso": "isotropic",
    "tri_aniso": "anisotropic",
}


@dataclasses.dataclass(frozen=True)
class RefinerTrainConfig:
    """Stage-2 experiment: data, frozen flow net, refiner variant, supervision and loss weights."""

    data: Path = Path("data/train")
    """A data_gen dataset directory (``python -m data_gen --preset train``)."""
    workdir: Path = Path("runs/refiner")
    """Run directory: config.json, metrics.jsonl, checkpoints/, flow_cache/, refiner.msgpack."""
    flow_weights: Path | None = None
    """CoarseFlowNet weights (``save_params`` file); None uses the weights shipped in the package."""
    init_weights: Path | None = None
    """Start from these exported refiner weights (fine-tuning) instead of a random initialisation;
    the refiner architecture must be theirs."""
    strategy: Strategy = "tri_aniso"
    """Weight-supervision strategy (table in the module docstring); also fixes ``refiner.weights``."""
    refiner: RefinerConfig = RefinerConfig()
    """Refiner architecture; ``patches`` selects triplet vs two-patch, ``weights`` is overridden
    by ``strategy``."""
    seq_len: int = 24
    """Frames per training sequence N (the paper's 24)."""
    tracks_per_sequence: int = 32
    """Tracks sampled per sequence and step (padded with masked tracks when fewer qualify)."""
    sequences_per_step: int = 2
    """Sequences per optimiser step."""
    max_sequences: int | None = None
    """Use only the first this many sequences of ``data`` (None: all)."""
    min_parallax_deg: float = 1.0
    """Tracks whose largest parallax to frame 0 is below this are excluded (paper: "insufficient
    accumulated parallax"); they make triangulation ill-posed."""
    lambda_tri: float = 320.0
    """Weight of the triangulation loss (paper: 320)."""
    lambda_nll: float = 0.05
    """Weight of the reprojection-NLL loss of the NLL strategies."""
    lambda_start: float = 1.0
    """With the LK readout in the loop (``refiner.lk_iterations > 0``): weight of the same L1 offset
    loss on FlowDec's own offset, where the LK starts.  The converged alignment hardly depends on
    its start (not at all under ``lk_adjoint="implicit"``), so without it FlowDec would learn only
    where the LK rejects a track."""
    coarse_lk: bool = False
    """Move each coarse position by the half-resolution LK before the refiner, as the shipped
    tracker does (``Tracker(coarse_lk=True)``, ``kltnet_jax.models.half_resolution_lk``): the
    refiner then trains on the coarse positions it sees at run time."""
    tri_iterations: int = 2
    """Damped Gauss-Newton updates after the DLT (paper: 2)."""
    damping: float = 0.1
    """Damping lambda of the Gauss-Newton normal matrix (paper: 0.1)."""
    adjoint: Literal["unrolled", "implicit"] = "unrolled"
    """How gradients pass through the triangulation (see ``geometry.triangulate``)."""
    unroll: Literal["batched", "per_sequence"] = "batched"
    """How the recurrence runs over a step's sequences (``make_loss_fn``): one time-major scan for
    all of them, or a vmap of per-sequence scans (the original program); same loss."""
    compute_dtype: ComputeDtype = "float32"
    """Dtype the refiner computes in; parameters, optimiser state, positions, triangulation and
    losses stay float32 (``train._precision``)."""
    seed: int = 0
    """Data-order and initialisation seed."""
    optim: OptimConfig = OptimConfig(total_steps=2000, lr=5e-4, warmup_steps=100)
    loop: LoopConfig = LoopConfig(checkpoint_every=100, log_every=10)
    median_sequences: int = 8
    """Sequences used after training to measure the median predicted scale s (stored with the
    weights for the tracker's normalisation)."""

    def __post_init__(self):
        if self.seq_len < 3:
            raise ValueError(f"seq_len must be >= 3, got {self.seq_len}")
        if self.tracks_per_sequence < 1 or self.sequences_per_step < 1:
            raise ValueError("tracks_per_sequence and sequences_per_step must be >= 1")

    @property
    def model_config(self) -> RefinerConfig:
        return dataclasses.replace(self.refiner, weights=WEIGHTS_OF[self.strategy])


# ---------------------------------------------------------------------------------------------
# Objective


def sequence_loss(
    model: TriPatchRefiner,
    params,
    batch: dict[str, jax.Array],
    cfg: RefinerTrainConfig,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Loss of one sequence: ``batch`` holds ``frames (N, H, W)``, ``flows (N-1, h4, w4, 2)``,
    ``gt (N, P, 2)``, ``track_mask (P,)``, ``K (3, 3)``, ``R (N, 3, 3)``, ``t (N, 3)``."""
    apply = mixed_apply(model.apply, cfg.compute_dtype)
    refine = lambda *a: apply(params, *a)  # noqa: E731
    u = refine_sequences(
        refine,
        batch["frames"][None],
        batch["flows"][None],
        batch["gt"][None, 0],
        patch_size=cfg.refiner.patch_size,
        coarse_lk=cfg.coarse_lk,
    )
    return unrolled_loss(jax.tree.map(lambda a: a[0], u), batch, cfg)


def unrolled_loss(
    u: Unrolled, batch: dict[str, jax.Array], cfg: RefinerTrainConfig
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The loss of one sequence from its unrolled recurrence ``u`` (fields ``(N-1, P, ...)``);
    ``batch`` as in :func:`sequence_loss`."""
    gt = batch["gt"][1:]
    m = batch["track_mask"][None, :] & u.patch_valid  # (N-1, P)
    mf = m.astype(u.positions.dtype)
    n_obs = jnp.maximum(mf.sum(), 1.0)

    l_off = losses.offset_l1(u.offset, gt - u.coarse, m)
    err_ref = jnp.linalg.norm(gt - u.positions, axis=-1)
    err_coarse = jnp.linalg.norm(gt - u.coarse, axis=-1)
    aux = {
        "l_offset": l_off,
        "epe_refined": (err_ref * mf).sum() / n_obs,
        "epe_coarse": (err_coarse * mf).sum() / n_obs,
        "scale_mean": (u.scale * mf).sum() / n_obs,
        "obs": mf.sum(),
    }
    loss = l_off
    if u.start is not None and cfg.lambda_start > 0:
        l_start = losses.offset_l1(u.start, gt - u.coarse, m)
        loss = loss + cfg.lambda_start * l_start
        aux["l_start"] = l_start
    if cfg.strategy.startswith("tri"):
        x = geometry.pixel_to_normalized(u.positions, batch["K"])  # (N-1, P, 2)
        R, t = batch["R"][1:], batch["t"][1:]
        P_ = x.shape[1]
        xs = jnp.swapaxes(x, 0, 1)
        Ws = jnp.swapaxes(u.W, 0, 1)
        ms = jnp.swapaxes(m, 0, 1)
        Rb = jnp.broadcast_to(R[None], (P_,) + R.shape)
        tb = jnp.broadcast_to(t[None], (P_,) + t.shape)
        res = geometry.triangulate_result(
            xs, Rb, tb, Ws, ms, iterations=cfg.tri_iterations, damping=cfg.damping, adjoint=cfg.adjoint
        )
        per_track = geometry.triangulation_loss(xs, res.point, Rb, tb, ms)  # (P,)
        use = batch["track_mask"] & res.valid & (ms.sum(-1) >= 2)
        l_tri = jnp.where(use, per_track, 0.0).sum() / jnp.maximum(use.sum(), 1)
        loss = loss + cfg.lambda_tri * l_tri
        aux["l_tri"] = l_tri
        aux["tri_valid"] = use.mean()
    elif cfg.strategy.startswith("nll"):
        l_nll = losses.gaussian_nll(gt - u.positions, u.W, m)
        loss = loss + cfg.lambda_nll * l_nll
        aux["l_nll"] = l_nll
    return loss, aux


def make_loss_fn(model: TriPatchRefiner, cfg: RefinerTrainConfig):
    """``(params, batch, key) -> (loss, aux)`` averaged over the batch's sequences.

    ``cfg.unroll = "batched"`` runs the recurrence of all sequences in one time-major scan
    (:func:`~kltnet_jax.models.refine_sequences`, the refiner called once per frame on every
    track of the batch); ``"per_sequence"`` vmaps :func:`sequence_loss` (the original program).
    Same maths; the per-sequence loss is :func:`unrolled_loss` in both."""

    if cfg.unroll == "per_sequence":

        def loss_fn(params, batch, key):
            del key
            loss, aux = jax.vmap(lambda b: sequence_loss(model, params, b, cfg))(batch)
            return loss.mean(), jax.tree.map(jnp.mean, aux)

        return loss_fn
    if cfg.unroll != "batched":
        raise ValueError(f"unroll must be 'batched' or 'per_sequence', got {cfg.unroll!r}")

    def loss_fn(params, batch, key):
        del key
        apply = mixed_apply(model.apply, cfg.compute_dtype)
        # X0's features once per track, not once per frame (same maths, a third of FeatEnc saved).
        reference = mixed_apply(functools.partial(reference_patch, model), cfg.compute_dtype)
        u = refine_sequences(
            lambda *a: apply(params, *a),
            batch["frames"],
            batch["flows"],
            batch["gt"][:, 0],
            patch_size=cfg.refiner.patch_size,
            reference=lambda x0: reference(params, x0),
            coarse_lk=cfg.coarse_lk,
        )
        loss, aux = jax.vmap(lambda uu, b: unrolled_loss(uu, b, cfg))(u, batch)
        return loss.mean(), jax.tree.map(jnp.mean, aux)

    return loss_fn


# ---------------------------------------------------------------------------------------------
# Data


class SequenceSource:
    """Deterministic stage-2 batches from a data_gen dataset: ``batch(step)`` depends only on the
    step and the seed, so a resumed run sees the same data as an uninterrupted one."""

    def __init__(self, cfg: RefinerTrainConfig, flow_fn, flow_id: str, cache_bytes: int = 2 << 30):
        import collections
        import threading

        import data_gen

        self.cfg = cfg
        # Decoded grayscale clips and their GT, kept in memory up to cache_bytes (least recently
        # used out first): PNG decoding dominated the host side of a step.  Values are what
        # the uncached path computes, so batches do not depend on the cache.
        self._cache: collections.OrderedDict[int, dict[str, np.ndarray]] = collections.OrderedDict()
        self._cache_bytes, self._cached = cache_bytes, 0
        self._lock = threading.Lock()
        self.ds = data_gen.Dataset(cfg.data)
        n = len(self.ds) if cfg.max_sequences is None else min(cfg.max_sequences, len(self.ds))
        self.flow_fn = flow_fn
        # Keyed by the flow weights: a cache made with other weights is never reused.
        self.cache = Path(cfg.workdir) / "flow_cache" / flow_id
        self.cache.mkdir(parents=True, exist_ok=True)
        self.gray_cache = Path(cfg.workdir) / "gray_cache"
        self.gray_cache.mkdir(parents=True, exist_ok=True)
        self.candidates: list[np.ndarray] = []
        self.indices: list[int] = []
        N = cfg.seq_len
        for i in range(n):
            tr = self.ds.tracks(i)
            if tr.tracks.shape[0] < N:
                continue
            vis = tr.visible[:N].all(axis=0)
            par = np.where(tr.visible[:N], tr.parallax[:N], 0).max(axis=0)
            ok = np.flatnonzero(vis & (par >= np.radians(cfg.min_parallax_deg)))
            if len(ok):
                self.indices.append(i)
                self.candidates.append(ok)
        if not self.indices:
            raise ValueError(
                f"no sequence in {cfg.data} has tracks visible for {N} frames with parallax >= "
                f"{cfg.min_parallax_deg} deg"
            )

    def flows(self, i: int, frames_gray: np.ndarray) -> np.ndarray:
        return cached_array(
            self.cache / f"{self.ds.names[i]}_{self.cfg.seq_len}.npy",
            lambda: np.stack(
                [np.asarray(self.flow_fn(frames_gray[j], frames_gray[j + 1])) for j in range(len(frames_gray) - 1)]
            ),
        )

    def gray_frames(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The first ``seq_len`` frames of sequence ``i`` in grayscale, with K and the poses.

        The grayscale clip is stored once under ``<workdir>/gray_cache`` (float32, the values
        ``to_gray`` returns): decoding 24 PNGs and converting them took ~0.5 s per clip here, more
        than a training step's share of the device time once a dataset outgrows the memory cache."""
        N = self.cfg.seq_len
        K, T_world_cam = self.ds.calibration(i)
        frames = cached_array(
            self.gray_cache / f"{self.ds.names[i]}_{N}.npy", lambda: to_gray(self.ds.frames(i)[0][:N])
        )
        return frames, K, T_world_cam

    def _clip(self, k: int) -> dict[str, np.ndarray]:
        with self._lock:
            if k in self._cache:
                self._cache.move_to_end(k)
                return self._cache[k]
        N, i = self.cfg.seq_len, self.indices[k]
        frames, K, T_world_cam = self.gray_frames(i)
        clip = {
            "frames": frames,
            "flows": self.flows(i, frames).astype(np.float32),
            "tracks": self.ds.tracks(i).tracks[:N],
            "K": K,
            "T_world_cam": T_world_cam[:N],
        }
        size = sum(a.nbytes for a in clip.values())
        with self._lock:
            self._cache[k] = clip
            self._cached += size
            while self._cached > self._cache_bytes and len(self._cache) > 1:
                _, old = self._cache.popitem(last=False)
                self._cached -= sum(a.nbytes for a in old.values())
        return clip

    def sequence_item(self, k: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        cfg = self.cfg
        clip = self._clip(k)
        frames = clip["frames"]
        cand = self.candidates[k]
        P = cfg.tracks_per_sequence
        pick = rng.choice(cand, size=min(P, len(cand)), replace=False)
        mask = np.zeros(P, bool)
        mask[: len(pick)] = True
        pick = np.concatenate([pick, np.full(P - len(pick), pick[0])])
        T_cam_world = np.linalg.inv(clip["T_world_cam"])
        return {
            "frames": frames,
            "flows": clip["flows"],
            "gt": clip["tracks"][:, pick].astype(np.float32),
            "track_mask": mask,
            "K": clip["K"].astype(np.float32),
            "R": T_cam_world[:, :3, :3].astype(np.float32),
            "t": T_cam_world[:, :3, 3].astype(np.float32),
        }

    def batch(self, step: int) -> dict[str, np.ndarray]:
        rng = np.random.default_rng([self.cfg.seed, step])
        ks = rng.choice(
            len(self.indices), size=self.cfg.sequences_per_step, replace=len(self.indices) < self.cfg.sequences_per_step
        )
        items = [self.sequence_item(int(k), rng) for k in ks]
        return {key: np.stack([it[key] for it in items]) for key in items[0]}


# ---------------------------------------------------------------------------------------------
# Entry points


def median_scale(model, params, source: SequenceSource, n: int, *, spread: bool = False) -> float:
    """Median predicted scale ``s`` over up to ``n`` training sequences (all their tracks): the
    first ``n``, or with ``spread`` ``n`` evenly spaced over the dataset (a mixed dataset's
    sub-presets in proportion)."""
    fn = jax.jit(
        lambda p, b: jax.tree.map(
            lambda a: a[0],
            refine_sequences(
                lambda *a: model.apply(p, *a),
                b["frames"][None],
                b["flows"][None],
                b["gt"][None, 0],
                coarse_lk=source.cfg.coarse_lk,
            ),
        )
    )
    scales = []
    rng = np.random.default_rng(12345)
    count = min(n, len(source.indices))
    ks = np.linspace(0, len(source.indices) - 1, count).round().astype(int) if spread else range(count)
    for k in ks:
        k = int(k)
        b = source.sequence_item(k, rng)
        u = fn(params, {k_: jnp.asarray(v) for k_, v in b.items()})
        m = b["track_mask"][None, :] & np.asarray(u.patch_valid)
        scales.append(np.asarray(u.scale)[m])
    return float(np.median(np.concatenate(scales))) if scales else 1.0


def calibrate_lk_weight_gain(
    model, params, source: SequenceSource, target_median: float, n: int
) -> tuple[float, float]:
    """``(gain, median)`` for ``RefinerConfig.lk_weights="hessian"``: the median trace of the
    Hessian W at gain 1 over ``n`` sequences spread over ``source``, and the gain that moves it
    to ``target_median`` (the weights file's ``median_scale``), so that the tracker's division
    by that median leaves a median observation with the learned W's size."""
    cfg = dataclasses.replace(model.config, lk_weight_gain=1.0)
    if cfg.lk_weights != "hessian" or cfg.lk_iterations <= 0:
        raise ValueError("calibrate_lk_weight_gain needs a refiner with lk_weights='hessian' and lk_iterations > 0")
    med = median_scale(type(model)(cfg), params, source, n, spread=True)
    return float(target_median / med), med


def train_refiner(
    cfg: RefinerTrainConfig,
    flow_fn=None,
    flow_id: str = "custom",
    flow_sha256: str | None = None,
    eval_fn_for=None,
):
    """Train, export ``<workdir>/refiner.msgpack`` (+ metadata with the median scale), return the
    :class:`~kltnet_jax.train.FitResult`.

    ``eval_fn_for(model) -> eval_fn(params, step) -> {name: float}`` (e.g.
    ``kltnet_jax.eval.probes.training_probe``) is called every ``cfg.loop.eval_every`` steps and
    logged to metrics.jsonl with an ``eval/`` prefix.

    ``flow_fn(gray0, gray1) -> (h4, w4, 2)`` overrides the CoarseFlowNet of ``cfg.flow_weights``
    (tests use it); ``flow_id`` then names its flow cache and ``flow_sha256`` (the SHA-256 of the
    weights behind ``flow_fn``, if any) is recorded in the export's metadata: a refiner is only
    meaningful with the coarse flow it was trained on."""
    flow_fn, flow_id, flow_sha256 = _flow(cfg, flow_fn, flow_id, flow_sha256)
    source = SequenceSource(cfg, flow_fn, flow_id)
    model, params = init_refiner(jax.random.key(cfg.seed), cfg.model_config)
    # ConfDec_lk is the one head a fine-tune may add to its start (zero-initialised: same outputs).
    params, init_sha = initial_params(params, cfg.init_weights, ("ConfDec_lk",) if cfg.model_config.conf_lk else ())
    result = fit(
        make_loss_fn(model, cfg),
        params,
        source.batch,
        cfg.workdir,
        optim=cfg.optim,
        loop=cfg.loop,
        config=cfg,
        eval_fn=None if eval_fn_for is None else eval_fn_for(model),
    )
    # Every process measures the median scale (the parameters are global arrays), process 0 writes.
    init_meta = {
        "init_weights": None if cfg.init_weights is None else str(cfg.init_weights),
        "init_weights_sha256": init_sha,
    }
    med = _export(
        cfg,
        model,
        result.params,
        source,
        Path(cfg.workdir) / "refiner.msgpack",
        cfg.optim.total_steps,
        result.wall_time_s,
        flow_sha256,
        extra=init_meta,
    )
    if is_primary():
        (Path(cfg.workdir) / "median_scale.json").write_text(json.dumps({"median_scale": med}))
    return result


def _flow(cfg: RefinerTrainConfig, flow_fn, flow_id: str, flow_sha256: str | None):
    """``(flow_fn, flow_id, flow_sha256)``: the given flow, or the CoarseFlowNet of ``cfg.flow_weights``."""
    if flow_fn is not None:
        return flow_fn, flow_id, flow_sha256
    from kltnet_jax.pretrained import SHIPPED, FlowPredictor, read_weights

    path = cfg.flow_weights or SHIPPED["coarse_flow"]
    sha = read_weights(path)[1]["sha256"]
    return FlowPredictor.load(path).pair_flow, sha[:16], sha


def _export(
    cfg: RefinerTrainConfig,
    model,
    params,
    source: SequenceSource,
    path: Path,
    steps: int,
    wall_time_s: float | None,
    flow_sha256: str | None,
    extra: dict | None = None,
) -> float:
    """Measure the median scale on ``source`` and (process 0) write ``path`` + sidecar with it and
    the run's provenance; returns the median scale."""
    from kltnet_jax.io import save_params

    med = median_scale(model, params, source, cfg.median_sequences)
    meta = {
        "kind": "refiner",
        "model_config": dataclasses.asdict(cfg.model_config),
        "strategy": cfg.strategy,
        "median_scale": med,
        "steps": steps,
        "seed": cfg.seed,
        "data": str(cfg.data),
        "data_manifest_seed": source.ds.manifest.get("seed"),
        "flow_weights_sha256": flow_sha256,
        "train_wall_time_s": wall_time_s,
        **(extra or {}),
    }
    if is_primary():
        save_params(path, params, meta)
    return med


def export_checkpoint(
    workdir: str | Path,
    out: str | Path,
    *,
    step: int | None = None,
    flow_fn=None,
    flow_id: str = "custom",
    flow_sha256: str | None = None,
) -> Path:
    """Export one checkpoint of a stage-2 run directory (default: the latest) as a weights file
    like the one :func:`train_refiner` writes at the end, to look at a run while it trains.

    The run's own ``config.json`` gives the experiment (its refiner, data and median-scale
    sequences); ``flow_fn`` as in :func:`train_refiner`.  The metadata's ``steps`` is the
    checkpoint's step, ``total_steps`` the run's budget, ``train_wall_time_s`` the checkpoint's
    cumulative wall time.  Raises ``FileNotFoundError`` for a directory without ``config.json``
    or checkpoints and ``ValueError`` for a step that is not on disk."""
    from kltnet_jax.io import dataclass_from_record

    from ._checkpoint import RunCheckpoints, load_params

    workdir = Path(workdir)
    if not (workdir / "config.json").is_file():
        raise FileNotFoundError(f"{workdir}: no config.json (not a train-refiner run directory)")
    record = json.loads((workdir / "config.json").read_text())
    cfg = dataclass_from_record(RefinerTrainConfig, record["experiment"])
    with RunCheckpoints(workdir, read_only=True) as ckpts:
        steps = ckpts.all_steps()
        step = steps[-1] if step is None and steps else step
        if step is None:
            raise FileNotFoundError(f"{workdir}: no checkpoints")
        if step not in steps:
            raise ValueError(f"{workdir}: no checkpoint at step {step} (on disk: {steps})")
        wall = ckpts.restore_meta(step).get("wall_time_s")
    model, init = init_refiner(jax.random.key(cfg.seed), cfg.model_config)
    params = load_params(workdir, init, step=step)
    flow_fn, flow_id, flow_sha256 = _flow(cfg, flow_fn, flow_id, flow_sha256)
    source = SequenceSource(cfg, flow_fn, flow_id)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    _export(
        cfg,
        model,
        params,
        source,
        out,
        step,
        wall,
        flow_sha256,
        {"total_steps": cfg.optim.total_steps, "exported_from": str(workdir)},
    )
    return out
