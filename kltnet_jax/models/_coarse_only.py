"""The "no refiner" ablation (paper R1) as a refiner: the coarse position, W = I, no parameters.

Lets every tracker path (online with redetection, offline, the VIO front end) run CoarseFlowNet
alone through the same step, so an R1 row differs from R6 only in the refinement.  With
``config.lk_iterations > 0`` the coarse position is polished by the refiner's Lucas-Kanade readout
(``lk_readout``, from offset 0): the shipped readout without any learned part, the ``coarse_lk``
row that isolates what FlowDec's offset adds."""

from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._refiner import RefinerConfig, RefinerOutput, lk_readout


class CoarseOnlyRefiner(nn.Module):
    """Offset 0 (or the LK readout's, from 0, when ``config.lk_iterations > 0``), W = I, scale 1
    for every track; ``config.patch_size`` sizes the patches the tracker cuts (their validity is
    what ends a track at the image border)."""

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
        offset = jnp.zeros(batch + (2,), dtype)
        if self.config.lk_iterations > 0:
            r = x_cur.shape[-1]
            flat = lambda a: a.reshape((-1, r, r))  # noqa: E731
            m = None if masks is None else tuple(flat(a) for a in masks)
            lk_offset, _, _ = lk_readout(self.config, flat(x0), flat(x_prev), flat(x_cur), offset.reshape((-1, 2)), m)
            offset = lk_offset.reshape(batch + (2,))
        return RefinerOutput(
            offset=offset,
            raw=jnp.zeros(batch + (3,), dtype),
            W=jnp.broadcast_to(jnp.eye(2, dtype=dtype), batch + (2, 2)),
            scale=jnp.ones(batch, dtype),
        )
