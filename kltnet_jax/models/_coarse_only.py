"""The "no refiner" ablation (paper R1) as a refiner: the coarse position, W = I, no parameters.

Lets every tracker path (online with redetection, offline, the VIO front end) run CoarseFlowNet
alone through the same step, so an R1 row differs from R6 only in the refinement."""

from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._refiner import RefinerConfig, RefinerOutput


class CoarseOnlyRefiner(nn.Module):
    """Offset 0, W = I, scale 1 for every track; ``config.patch_size`` sizes the patches the
    tracker still cuts (their validity is what ends a track at the image border)."""

    config: RefinerConfig = RefinerConfig(weights="none")

    @nn.compact
    def __call__(
        self,
        x0: Float[Array, "*batch r r"],
        x_prev: Float[Array, "*batch r r"],
        x_cur: Float[Array, "*batch r r"],
        f_coarse: Float[Array, "*batch 2"],
        f_prev: Float[Array, "*batch 2"],
        masks=None,
    ) -> RefinerOutput:
        batch = f_coarse.shape[:-1]
        dtype = f_coarse.dtype
        return RefinerOutput(
            offset=jnp.zeros(batch + (2,), dtype),
            raw=jnp.zeros(batch + (3,), dtype),
            W=jnp.broadcast_to(jnp.eye(2, dtype=dtype), batch + (2, 2)),
            scale=jnp.ones(batch, dtype),
        )
