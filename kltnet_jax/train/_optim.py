"""The optimiser of both training stages, built from an ``OptimConfig``."""

from __future__ import annotations

import jax
import optax

from ._config import OptimConfig


def make_schedule(cfg: OptimConfig) -> optax.Schedule:
    """Learning rate as a function of the update count (0-based): linear warm-up, then decay.

    optax evaluates it at the update's 0-based count, so with a warm-up the first update has lr 0
    (a no-op: AdamW scales the decay term by the lr too); ``schedule(warmup_steps) == lr`` and
    ``schedule(total_steps) == lr * final_lr_factor`` (``lr`` for ``decay="constant"``).
    """
    end = cfg.lr * cfg.final_lr_factor
    decay_steps = cfg.total_steps - cfg.warmup_steps
    if cfg.decay == "cosine":
        decay = optax.cosine_decay_schedule(cfg.lr, max(decay_steps, 1), alpha=cfg.final_lr_factor)
    elif cfg.decay == "linear":
        decay = optax.linear_schedule(cfg.lr, end, max(decay_steps, 1))
    elif cfg.decay == "constant":
        decay = optax.constant_schedule(cfg.lr)
    else:
        raise ValueError(f"unknown decay {cfg.decay!r}")
    if cfg.warmup_steps == 0:
        return decay
    warmup = optax.linear_schedule(0.0, cfg.lr, cfg.warmup_steps)
    return optax.join_schedules([warmup, decay], boundaries=[cfg.warmup_steps])


def make_optimizer(cfg: OptimConfig) -> optax.GradientTransformation:
    """Global-norm clipping followed by AdamW on ``make_schedule(cfg)``."""
    min_ndim = cfg.decay_min_ndim

    def decay_mask(params):
        return jax.tree.map(lambda p: p.ndim >= min_ndim, params)

    adamw = optax.adamw(
        make_schedule(cfg), b1=cfg.b1, b2=cfg.b2, eps=cfg.eps, weight_decay=cfg.weight_decay, mask=decay_mask
    )
    if cfg.clip_norm is None:
        return adamw
    return optax.chain(optax.clip_by_global_norm(cfg.clip_norm), adamw)
