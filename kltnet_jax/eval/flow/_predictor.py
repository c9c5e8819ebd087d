"""The CoarseFlowNet that ``kltnet eval-flow`` scores: the shipped or exported weights.  A
``train-flow`` run directory's latest checkpoint is read by the training layer
(``kltnet_jax.train.flow.load_run_flow_predictor``), which the command calls for a directory."""

from __future__ import annotations

from pathlib import Path
from typing import Any


def load_flow_predictor(weights: Path | None) -> tuple[Any, dict[str, Any]]:
    """A :class:`~kltnet_jax.pretrained.FlowPredictor` and a description of where it came from.

    ``weights``: None (the shipped weights) or an exported ``.msgpack`` file.  The description has
    ``source`` ("export"), ``path`` and the export's training metadata.
    """
    from kltnet_jax.io import read_params_metadata
    from kltnet_jax.pretrained import SHIPPED, FlowPredictor

    if weights is not None and Path(weights).is_dir():
        raise ValueError(
            f"{weights} is a directory: a train-flow run directory is loaded by "
            "kltnet_jax.train.flow.load_run_flow_predictor (kltnet eval-flow does it for you)"
        )
    path = Path(weights) if weights is not None else SHIPPED["coarse_flow"]
    pred = FlowPredictor.load(path)  # a missing file raises with the shipped-weights hint
    meta = read_params_metadata(path)
    keep = ("command", "seed", "steps", "wall_time_s", "param_count", "sha256")
    return pred, {"source": "export", "path": str(path), **{k: meta[k] for k in keep if k in meta}}
