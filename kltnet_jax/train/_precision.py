"""Mixed precision for training: parameters and optimiser state stay float32, the model computes in
``compute_dtype``.

The cast happens at the model boundary: floating parameters and inputs are cast down before
``apply`` and floating outputs back to float32 after it, so losses, geometry (triangulation) and
coordinates stay in float32, and the gradient of the cast hands float32 gradients to the optimiser.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Literal

import jax
import jax.numpy as jnp

ComputeDtype = Literal["float32", "bfloat16"]


def cast_floating(tree, dtype) -> Any:
    """``tree`` with every floating-point array leaf cast to ``dtype`` (integers, booleans and
    PRNG keys unchanged)."""

    def cast(x):
        if isinstance(x, (jax.Array, float)) or hasattr(x, "dtype"):
            x = jnp.asarray(x)
            if jnp.issubdtype(x.dtype, jnp.floating):
                return x.astype(dtype)
        return x

    return jax.tree.map(cast, tree)


def mixed_apply(apply: Callable[..., Any], compute_dtype: ComputeDtype) -> Callable[..., Any]:
    """``apply(params, *args, **kw)`` computed in ``compute_dtype``, returning float32 outputs.

    With ``"float32"`` it is ``apply`` itself (no casts in the graph)."""
    if compute_dtype == "float32":
        return apply
    if compute_dtype != "bfloat16":
        raise ValueError(f"compute_dtype must be 'float32' or 'bfloat16', got {compute_dtype!r}")
    dtype = jnp.bfloat16

    def wrapped(params, *args, **kwargs):
        out = apply(cast_floating(params, dtype), *cast_floating(args, dtype), **kwargs)
        return cast_floating(out, jnp.float32)

    return wrapped
