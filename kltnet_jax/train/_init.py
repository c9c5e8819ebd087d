"""Starting a run from exported weights (fine-tuning) instead of a random initialisation."""

from __future__ import annotations

import hashlib
from collections.abc import Collection
from pathlib import Path

import flax.serialization
import jax
import jax.numpy as jnp


def _key(entry) -> str:
    return str(getattr(entry, "key", getattr(entry, "idx", entry)))


def initial_params(init, init_weights: Path | None, may_add: Collection[str] = ()):
    """``init`` (the random initialisation, which also gives the structure), or the parameters of
    the export ``init_weights`` restored into that structure; with the export's SHA-256 (None for
    a random start), recorded in the new export's metadata.

    ``may_add`` names modules that this architecture adds to the export's (zero-initialised heads,
    e.g. ``ConfDec_lk``): their parameters keep ``init`` where the export has none.  Any other
    difference (a parameter missing from the export, one it has and this model does not, another
    shape) is a ValueError naming the file and the parameter."""
    if init_weights is None:
        return init, None
    path = Path(init_weights)
    data = path.read_bytes()
    try:
        raw = flax.serialization.msgpack_restore(data)
    except Exception as e:  # not a msgpack export at all
        raise ValueError(f"{path}: not an exported weights file ({e})") from None

    def fail(msg: str):
        raise ValueError(f"{path}: its parameters do not fit this run's architecture ({msg})")

    used: set[tuple[str, ...]] = set()

    def take(where, a):
        keys = tuple(_key(e) for e in where)
        node = raw
        for name in keys:
            if not isinstance(node, dict) or name not in node:
                if any(k in may_add for k in keys):
                    return a
                fail(f"{jax.tree_util.keystr(where)} is missing from the export")
            node = node[name]
        b = jnp.asarray(node, a.dtype)
        if b.shape != a.shape:
            fail(f"{jax.tree_util.keystr(where)} is {b.shape}, this model's is {a.shape}")
        used.add(keys)
        return b

    params = jax.tree_util.tree_map_with_path(take, init)

    def leaves(node, prefix=()):
        if isinstance(node, dict):
            for k, v in node.items():
                yield from leaves(v, prefix + (str(k),))
        else:
            yield prefix

    extra = [k for k in leaves(raw) if k not in used]
    if extra:
        fail(f"the export has {'/'.join(extra[0])}, which this model does not")
    return params, hashlib.sha256(data).hexdigest()
