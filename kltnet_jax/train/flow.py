"""Stage 1: train CoarseFlowNet on data_gen flow pairs with the Mixture-of-Laplace loss.

The network sees 1/4-resolution frames and predicts 1/4-resolution flow (in 1/4-resolution
pixels).  Ground truth is the exact full-resolution flow from depth + pose, reduced to the 1/4 grid
by averaging each 4x4 block; a block is valid only when all 16 of its pixels are (no occlusion
edge or invalid depth inside it), and its flow is divided by 4 into 1/4-resolution pixels.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from kltnet_jax import losses
from kltnet_jax.models import CoarseFlowConfig, init_coarse_flow, quarter_flow
from kltnet_jax.train._augment import AugmentConfig, augment_pair
from kltnet_jax.train._config import LoopConfig, OptimConfig
from kltnet_jax.train._init import initial_params
from kltnet_jax.train._loop import fit
from kltnet_jax.train._parallel import is_primary
from kltnet_jax.train._precision import ComputeDtype, mixed_apply


@dataclasses.dataclass(frozen=True)
class FlowTrainConfig:
    """Stage-1 experiment: data, architecture, augmentation, optimiser."""

    data: Path = Path("data/train")
    """A data_gen dataset directory; every consecutive frame pair is a training pair."""
    workdir: Path = Path("runs/flow")
    """Run directory: config.json, metrics.jsonl, checkpoints/, coarse_flow.msgpack."""
    model: CoarseFlowConfig = CoarseFlowConfig()
    """CoarseFlowNet architecture."""
    batch_size: int = 4
    """Pairs per optimiser step."""
    max_pairs: int | None = None
    """Use only the first this many pairs of the dataset (None: all)."""
    augment: AugmentConfig = AugmentConfig(crop_size=(256, 320), flow_stride=4)
    """Crop (full-resolution pixels, multiples of 16), flip and photometric jitter."""
    gamma: float = 0.85
    """Iteration weighting of the sequence loss (SEA-RAFT: 0.85)."""
    max_flow: float = 400.0
    """GT flow magnitudes above this (full-resolution pixels) are masked out."""
    l1_weight: float = 1.0
    """Weight of RAFT's plain L1 sequence loss added to the MoL loss (0: pure MoL, as the paper).
    On by default: with pure MoL on a CPU budget the wide component absorbs the loss first (the MoL
    loss falls while the EPE rises above the zero-flow EPE), so the flow gets almost no gradient."""
    match_weight: float = 1.0
    """Weight of the auxiliary matching loss ``losses.match_loss`` on the FEN features (0: off).
    Trains FEN to make the correlation peak at the true match directly, instead of only through
    the recurrent update (which starts reading the correlation only once the features match)."""
    compute_dtype: ComputeDtype = "float32"
    """Dtype the network computes in; parameters, optimiser state and losses stay float32
    (``train._precision``).  "bfloat16" halves activation memory and speeds up accelerators."""
    seed: int = 0
    """Data-order and initialisation seed."""
    init_weights: Path | None = None
    """Start from these exported CoarseFlowNet weights (fine-tuning, e.g. the shipped
    ``kltnet_jax/weights/coarse_flow.msgpack`` on another data mix) instead of a random
    initialisation; ``model`` must be their architecture."""
    optim: OptimConfig = OptimConfig(total_steps=2500, lr=1e-3, warmup_steps=50, weight_decay=1e-5)
    loop: LoopConfig = LoopConfig(checkpoint_every=100, log_every=10)


class PairSource:
    """Deterministic batches of flow pairs: ``batch(step)`` depends only on (seed, step)."""

    def __init__(self, cfg: FlowTrainConfig):
        import data_gen

        self.cfg = cfg
        self.ds = data_gen.Dataset(cfg.data)
        n = self.ds.num_flow_pairs
        self.n = n if cfg.max_pairs is None else min(n, cfg.max_pairs)
        if self.n == 0:
            raise ValueError(f"{cfg.data} holds no flow pairs")
        # Decoding PNGs and recomputing exact GT flow costs ~0.1 s a pair; kept in memory as
        # uint8 frames + 1/4 flow (~2 MB a pair at 640x480) after first use.
        self._cache: dict[int, tuple] = {}

    def _load(self, k: int) -> tuple:
        if k not in self._cache:
            p = self.ds.flow_pair(k)
            q, ok = quarter_flow(p.flow, p.valid, self.cfg.model.downsample)
            self._cache[k] = (p.frame0, p.frame1, q, ok)
        return self._cache[k]

    def item(self, k: int) -> dict[str, np.ndarray]:
        f0, f1, q, ok = self._load(k)
        return {
            "img1": f0.astype(np.float32) / 255.0,
            "img2": f1.astype(np.float32) / 255.0,
            "flow_q": q,
            "valid_q": ok,
        }

    def batch(self, step: int) -> dict[str, np.ndarray]:
        rng = np.random.default_rng([self.cfg.seed, step])
        ks = rng.choice(self.n, size=self.cfg.batch_size, replace=self.n < self.cfg.batch_size)
        items = [self.item(int(k)) for k in ks]
        return {key: np.stack([it[key] for it in items]) for key in items[0]}


def make_loss_fn(model, cfg: FlowTrainConfig):
    max_flow_q = cfg.max_flow / cfg.model.downsample
    apply = mixed_apply(model.apply, cfg.compute_dtype)

    def loss_fn(params, batch, key):
        keys = jax.random.split(key, batch["img1"].shape[0])
        img1, img2, flow_q, valid_q = jax.vmap(lambda k, a, b, f, v: augment_pair(k, a, b, f, v, cfg.augment))(
            keys, batch["img1"], batch["img2"], batch["flow_q"], batch["valid_q"]
        )
        out = apply(params, img1, img2)
        loss = losses.mol_loss(out.flows, out.mol, flow_q, valid_q, gamma=cfg.gamma, max_flow=max_flow_q)
        if cfg.l1_weight:
            loss = loss + cfg.l1_weight * losses.l1_sequence_loss(
                out.flows, flow_q, valid_q, gamma=cfg.gamma, max_flow=max_flow_q
            )
        if cfg.match_weight:
            from kltnet_jax.models import CoarseFlowNet

            f1 = apply(params, img1, method=CoarseFlowNet.encode)
            f2 = apply(params, img2, method=CoarseFlowNet.encode)
            u = cfg.model.upsample
            B, hq, wq, _ = flow_q.shape
            f16 = flow_q.reshape(B, hq // u, u, wq // u, u, 2).mean((2, 4)) / u
            v16 = valid_q.reshape(B, hq // u, u, wq // u, u).all((2, 4))
            v16 = v16 & (jnp.linalg.norm(f16, axis=-1) < max_flow_q / u)
            loss = loss + cfg.match_weight * jnp.mean(jax.vmap(losses.match_loss)(f1, f2, f16, v16))
        # EPE reported in full-resolution pixels, the unit users compare against.
        epe = losses.epe(out.flows[-1], flow_q, valid_q, max_flow=max_flow_q) * cfg.model.downsample
        # The zero-flow EPE of the same crops: a net that learns nothing scores exactly this.
        epe_zero = losses.epe(jnp.zeros_like(flow_q), flow_q, valid_q, max_flow=max_flow_q) * cfg.model.downsample
        return loss, {"epe": epe, "epe_zero": epe_zero, "valid_share": valid_q.mean()}

    return loss_fn


def train_flow(cfg: FlowTrainConfig):
    """Train, export ``<workdir>/coarse_flow.msgpack`` with its metadata, return the FitResult."""
    from kltnet_jax.io import save_params

    source = PairSource(cfg)
    H, W = cfg.augment.crop_size or source.item(0)["img1"].shape[:2]
    model, params = init_coarse_flow(jax.random.key(cfg.seed), cfg.model, (H, W))
    params, init_sha = initial_params(params, cfg.init_weights)
    result = fit(
        make_loss_fn(model, cfg), params, source.batch, cfg.workdir, optim=cfg.optim, loop=cfg.loop, config=cfg
    )
    meta = {
        "kind": "coarse_flow",
        "model_config": dataclasses.asdict(cfg.model),
        "steps": cfg.optim.total_steps,
        "seed": cfg.seed,
        "data": str(cfg.data),
        "data_manifest_seed": source.ds.manifest.get("seed"),
        "train_wall_time_s": result.wall_time_s,
        "init_weights": None if cfg.init_weights is None else str(cfg.init_weights),
        "init_weights_sha256": init_sha,
    }
    if is_primary():
        save_params(Path(cfg.workdir) / "coarse_flow.msgpack", result.params, meta)
    return result


def load_run_flow_predictor(run: Path) -> tuple[Any, dict[str, Any]]:
    """The CoarseFlowNet of a ``train-flow`` run directory (model config from its
    ``config.json``, parameters from its latest checkpoint) as a
    :class:`~kltnet_jax.pretrained.FlowPredictor`, with a description (``source``
    "checkpoint", ``path``, ``step``)."""
    import json

    from kltnet_jax.models import CoarseFlowNet
    from kltnet_jax.pretrained import FlowPredictor
    from kltnet_jax.train._checkpoint import RunCheckpoints, load_params

    run = Path(run)
    cfg_path = run / "config.json"
    if not cfg_path.exists():
        raise FileNotFoundError(f"{run} is a directory but has no config.json: not a train-flow run directory")
    model_cfg = json.loads(cfg_path.read_text())["experiment"]["model"]
    fields = {f.name for f in dataclasses.fields(CoarseFlowConfig)}
    config = CoarseFlowConfig(
        **{k: tuple(v) if isinstance(v, list) else v for k, v in model_cfg.items() if k in fields}
    )
    # Pin the step so that the description names the checkpoint actually loaded while training
    # may be writing newer ones.
    with RunCheckpoints(run, read_only=True) as ckpts:
        step = ckpts.latest_step()
    if step is None:
        raise FileNotFoundError(f"no checkpoints in run directory {run}")
    params = load_params(run, step=step)
    return FlowPredictor(CoarseFlowNet(config), params), {"source": "checkpoint", "path": str(run), "step": int(step)}
