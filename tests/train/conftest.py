"""A tiny regression problem for the training-loop tests: a two-layer flax MLP fitting a fixed
random linear-plus-tanh target, with batches drawn deterministically from the step index."""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kltnet_jax.train import LoopConfig, OptimConfig


class TinyMLP(nn.Module):
    hidden: int = 16

    @nn.compact
    def __call__(self, x):
        return nn.Dense(1)(jnp.tanh(nn.Dense(self.hidden)(x)))[..., 0]


@dataclasses.dataclass(frozen=True)
class TinyProblem:
    dim: int = 4
    batch: int = 32
    data_seed: int = 123
    poison_step: int | None = None
    """batch_fn(poison_step) marks its batch so the loss becomes NaN."""

    def init_params(self):
        return TinyMLP().init(jax.random.key(0), jnp.zeros((1, self.dim)))["params"]

    def batch_fn(self, step: int):
        # Seeded by (data seed, step): the batch of a step never depends on what ran before.
        rng = np.random.default_rng((self.data_seed, step))
        x = rng.normal(size=(self.batch, self.dim)).astype(np.float32)
        w = np.linspace(-1.0, 1.0, self.dim, dtype=np.float32)
        y = np.tanh(x @ w) + 0.5 * x[:, 0]
        poison = np.float32(np.nan if step == self.poison_step else 0.0)
        return {"x": x, "y": y.astype(np.float32), "poison": poison}

    @staticmethod
    def loss_fn(params, batch, key):
        # Dropout-like input noise so the per-step key matters for reproducibility.
        x = batch["x"] + 0.01 * jax.random.normal(key, batch["x"].shape)
        pred = TinyMLP().apply({"params": params}, x)
        err = pred - batch["y"]
        loss = jnp.mean(err**2) + batch["poison"]
        return loss, {"mae": jnp.mean(jnp.abs(err))}


@pytest.fixture
def tiny():
    return TinyProblem()


@pytest.fixture
def optim():
    return OptimConfig(total_steps=12, lr=3e-2, warmup_steps=3, weight_decay=1e-4, clip_norm=1.0)


@pytest.fixture
def loop():
    return LoopConfig(seed=7, checkpoint_every=4, keep_checkpoints=5, progress=False)
