"""Starting a run from exported weights (fine-tuning) instead of a random initialisation."""

from __future__ import annotations

import hashlib
from pathlib import Path

import jax

from kltnet_jax.io import load_exported_params


def initial_params(init, init_weights: Path | None):
    """``init`` (the random initialisation, which also gives the structure), or the parameters of
    the export ``init_weights`` restored into that structure; with the export's SHA-256 (None for
    a random start), recorded in the new export's metadata.  An export of another architecture is
    a ValueError naming the file."""
    if init_weights is None:
        return init, None
    path = Path(init_weights)
    try:
        params = load_exported_params(path, init)
    except (ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{path}: its parameters do not fit this run's architecture ({e})") from None
    # flax restores into the target's structure without comparing shapes: compare them here.
    want = jax.tree_util.tree_flatten_with_path(init)[0]
    have = jax.tree.leaves(params)
    for (where, a), b in zip(want, have):
        if a.shape != b.shape:
            raise ValueError(
                f"{path}: its parameters do not fit this run's architecture "
                f"({jax.tree_util.keystr(where)} is {b.shape}, this model's is {a.shape})"
            )
    return params, hashlib.sha256(path.read_bytes()).hexdigest()
