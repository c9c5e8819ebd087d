"""End-point-error metrics as plain NumPy functions (one frame pair; errors in pixels).

``endpoint_errors`` and friends return the per-pixel (or per-corner) errors; the reductions
(``mean_error``, ``median_error``, ``fraction_below``) give NaN for an empty set, which the JSON
report writes as null and the table as "n/a".
"""

from __future__ import annotations

import numpy as np
from jaxtyping import Bool, Float


def endpoint_errors(
    flow: Float[np.ndarray, "H W 2"], flow_gt: Float[np.ndarray, "H W 2"], valid: Bool[np.ndarray, "H W"]
) -> Float[np.ndarray, " N"]:
    """``|flow - flow_gt|_2`` at the valid pixels (row-major order), float64."""
    d = np.asarray(flow, np.float64)[valid] - np.asarray(flow_gt, np.float64)[valid]
    return np.sqrt(np.sum(d * d, axis=-1))


def grid_endpoint_errors(
    flow: Float[np.ndarray, "h w 2"],
    flow_gt: Float[np.ndarray, "h w 2"],
    valid: Bool[np.ndarray, "h w"],
    scale: int,
) -> Float[np.ndarray, " N"]:
    """End-point errors of flows on a 1/``scale`` grid (in 1/``scale`` pixels), reported in
    full-resolution pixels (times ``scale``): comparable to the ``epe`` of stage-1 training."""
    return endpoint_errors(flow, flow_gt, valid) * scale


def corners_with_valid_gt(valid: Bool[np.ndarray, "H W"], corners: Float[np.ndarray, "P 2"]) -> Bool[np.ndarray, " P"]:
    """Whether the GT is valid at each corner ``(x, y)`` (rounded to the nearest pixel centre)."""
    xi = np.rint(corners[:, 0]).astype(np.int64)
    yi = np.rint(corners[:, 1]).astype(np.int64)
    return valid[yi, xi]


def corner_errors(
    flow: Float[np.ndarray, "H W 2"],
    flow_gt: Float[np.ndarray, "H W 2"],
    valid: Bool[np.ndarray, "H W"],
    corners: Float[np.ndarray, "P 2"],
) -> Float[np.ndarray, " Q"]:
    """EPE at the corners whose GT is valid, in corner order (corners sit at pixel centres, so
    no interpolation: each reads its nearest pixel)."""
    xi = np.rint(corners[:, 0]).astype(np.int64)
    yi = np.rint(corners[:, 1]).astype(np.int64)
    ok = valid[yi, xi]
    d = np.asarray(flow, np.float64)[yi[ok], xi[ok]] - np.asarray(flow_gt, np.float64)[yi[ok], xi[ok]]
    return np.sqrt(np.sum(d * d, axis=-1))


def mean_error(errors: Float[np.ndarray, " N"]) -> float:
    """Mean of ``errors``; NaN when there are none."""
    return float(errors.mean()) if errors.size else float("nan")


def median_error(errors: Float[np.ndarray, " N"]) -> float:
    """Median of ``errors``; NaN when there are none."""
    return float(np.median(errors)) if errors.size else float("nan")


def fraction_below(errors: Float[np.ndarray, " N"], threshold: float) -> float:
    """Share of ``errors`` strictly below ``threshold``; NaN when there are none."""
    return float(np.mean(errors < threshold)) if errors.size else float("nan")
