"""The ``kltnet eval-flow`` evaluator: runs the methods over frame pairs and returns the metrics
as a plain dict (no printing, no files: :func:`write_report` writes them)."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Iterable
from typing import Any

import numpy as np

import data_gen
from kltnet_jax.io import jsonable, machine_info
from kltnet_jax.ops import to_gray

from ._config import CornerConfig, FlowEvalConfig
from ._grid import block_flow, quarter_floor_flow, upsample_flow
from ._methods import Method, gftt_corners, make_methods
from ._metrics import corner_errors, corners_with_valid_gt, endpoint_errors, grid_endpoint_errors
from ._predictor import load_flow_predictor
from ._tally import ErrorTally


def evaluate_pairs(
    methods: dict[str, Method], pairs: Iterable[data_gen.FlowPair], corner_cfg: CornerConfig, *, grid: int
) -> dict[str, Any]:
    """Score ``methods`` on ``pairs`` (uint8 frames, GT flow in full-resolution pixels, valid).

    ``grid``: the 1/``grid`` grid of ``epe_quarter`` and ``gt_quarter`` (the model's
    ``CoarseFlowConfig.downsample``); a method whose output is on that grid is scored there as it
    is, any other output is block-averaged from full resolution.  One warm-up call per method and
    image size is made and not timed.

    Returns ``size`` (H, W of the first pair), ``pairs``, ``valid_pixels``, ``corners`` (with
    valid GT), ``max_gt_flow``, ``mean_gt_flow`` (over valid pixels: the EPE of zero flow),
    ``methods`` -> name -> :meth:`ErrorTally.summary`, and ``gt_quarter`` with the same keys: the
    block-averaged GT scored as a 1/``grid`` output (``ms_per_pair`` NaN).
    """
    tallies = {name: ErrorTally() for name in methods}
    floor = ErrorTally()
    warmed: set[tuple[str, tuple[int, ...]]] = set()
    size: list[int] | None = None
    n_pairs = n_pixels = n_corners = 0
    max_gt = gt_sum = 0.0
    for pair in pairs:
        f0, f1, gt, valid = pair.frame0, pair.frame1, pair.flow, pair.valid
        H, W = valid.shape
        size = size or [H, W]
        corners = gftt_corners(to_gray(np.asarray(f0), "uint8"), corner_cfg)
        gt_q, valid_q = block_flow(gt, valid, grid)
        n_pairs += 1
        n_pixels += int(valid.sum())
        n_corners += int(corners_with_valid_gt(valid, corners).sum())
        if valid.any():
            mag = np.linalg.norm(gt[valid].astype(np.float64), axis=-1)
            max_gt, gt_sum = max(max_gt, float(mag.max())), gt_sum + float(mag.sum())
        for name, method in methods.items():
            if (name, f0.shape) not in warmed:
                method(f0, f1)
                warmed.add((name, f0.shape))
            t0 = time.perf_counter()
            flow, scale = method(f0, f1)
            dt = time.perf_counter() - t0
            full = flow if scale == 1 else upsample_flow(flow, (H, W), scale)
            # An output on the 1/grid grid is scored there as it is, not as a re-blocked upsampling.
            q = flow[: H // grid, : W // grid] if scale == grid else block_flow(full, np.ones((H, W), bool), grid)[0]
            tallies[name].add(
                endpoint_errors(full, gt, valid),
                grid_endpoint_errors(q, gt_q, valid_q[: q.shape[0], : q.shape[1]], grid),
                corner_errors(full, gt, valid, corners),
                dt,
            )
        gq = quarter_floor_flow(gt, valid, grid)
        up = upsample_flow(gq, (H, W), grid)
        floor.add(
            endpoint_errors(up, gt, valid),
            grid_endpoint_errors(gq[: H // grid, : W // grid], gt_q, valid_q, grid),
            corner_errors(up, gt, valid, corners),
        )
    return {
        "size": size,
        "pairs": n_pairs,
        "valid_pixels": n_pixels,
        "corners": n_corners,
        "max_gt_flow": max_gt,
        # The EPE of predicting zero flow: how much there is to get right.
        "mean_gt_flow": gt_sum / n_pixels if n_pixels else float("nan"),
        "methods": {name: t.summary() for name, t in tallies.items()},
        "gt_quarter": floor.summary(),
    }


def evaluate_flow(
    cfg: FlowEvalConfig, *, predictor: Any = None, weights_description: dict[str, Any] | None = None
) -> dict[str, Any]:
    """Evaluate CoarseFlowNet, DIS and Farneback on ``cfg.data`` (and the motorcycle pair).

    Returns plain Python values (``kltnet_jax.io.jsonable``; NaN where nothing was measured):
    ``{"config", "weights", "grid", "machine", "synthetic", "motorcycle"?}``.  ``weights``
    describes the CoarseFlowNet (``source``, ``path``, ..., ``iterations``); ``grid`` is its
    output downsample (``epe_quarter`` / ``gt_quarter`` are on the 1/``grid`` grid); each data
    entry is :func:`evaluate_pairs`'s result, the synthetic one with ``pair_indices`` first.
    ``predictor`` overrides ``cfg.weights`` (a run directory's checkpoint, which ``kltnet
    eval-flow`` loads through the training layer; tests pass a randomly initialised model), and
    ``weights_description`` says where it came from.
    """
    if predictor is None:
        predictor, wdesc = load_flow_predictor(cfg.weights)
    else:
        wdesc = dict(weights_description or {"source": "given", "path": "<FlowPredictor passed in>"})
    if cfg.iterations is not None:
        predictor = predictor.with_iterations(cfg.iterations)
    wdesc["iterations"] = predictor.model.config.iterations
    grid = predictor.model.config.downsample
    methods = make_methods(cfg, predictor)
    result: dict[str, Any] = {
        "config": dataclasses.asdict(cfg),
        "weights": wdesc,
        "grid": grid,
        "machine": machine_info(),
    }
    ds = data_gen.Dataset(cfg.data)
    ks = data_gen.select_pairs(ds.num_flow_pairs, cfg.max_pairs, cfg.pair_stride)
    if not ks:
        raise ValueError(f"{cfg.data} holds no flow pairs to evaluate")
    result["synthetic"] = {
        "pair_indices": ks,
        **evaluate_pairs(methods, data_gen.flow_pairs(ds, ks), cfg.corners, grid=grid),
    }
    if cfg.motorcycle:
        pair = data_gen.motorcycle_pair(predictor.model.config.stride)
        result["motorcycle"] = evaluate_pairs(methods, [pair], cfg.corners, grid=grid)
    return jsonable(result)
