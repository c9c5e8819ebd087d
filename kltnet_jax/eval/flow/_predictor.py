"""The CoarseFlowNet that ``kltnet eval-flow`` scores: shipped or exported weights, or the latest
checkpoint of a ``train-flow`` run directory."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any


def load_flow_predictor(weights: Path | None) -> tuple[Any, dict[str, Any]]:
    """A :class:`~kltnet_jax.pretrained.FlowPredictor` and a description of where it came from.

    ``weights``: None (the shipped weights), an exported ``.msgpack`` file, or a run directory
    (model config from its ``config.json``, parameters from its latest checkpoint).  The
    description has ``source`` ("export" or "checkpoint"), ``path``, and the export's training
    metadata or the checkpoint's ``step``.
    """
    from kltnet_jax.models import CoarseFlowConfig, CoarseFlowNet
    from kltnet_jax.pretrained import SHIPPED, FlowPredictor
    from kltnet_jax.train import RunCheckpoints, load_params, read_params_metadata

    if weights is None or Path(weights).is_file() or not Path(weights).exists():
        path = Path(weights) if weights is not None else SHIPPED["coarse_flow"]
        pred = FlowPredictor.load(path)  # a missing file raises with the shipped-weights hint
        meta = read_params_metadata(path)
        keep = ("command", "seed", "steps", "wall_time_s", "param_count", "sha256")
        return pred, {"source": "export", "path": str(path), **{k: meta[k] for k in keep if k in meta}}
    run = Path(weights)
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
