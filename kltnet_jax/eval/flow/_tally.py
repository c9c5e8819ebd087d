"""Pooling one method's per-pair errors into the reported numbers."""

from __future__ import annotations

from typing import Any

import numpy as np

from ._metrics import fraction_below, mean_error, median_error

CORNER_THRESHOLD_PX = 1.0
"""``corners_within_1px``: the share of corners with an EPE strictly below this (pixels)."""


class ErrorTally:
    """Pooled errors of one method over pairs (full-resolution pixels)."""

    def __init__(self):
        self.all_sum, self.all_n = 0.0, 0
        self.grid_sum, self.grid_n = 0.0, 0
        self.corner_errors: list[np.ndarray] = []
        self.seconds: list[float] = []
        self.per_pair: list[dict[str, float]] = []

    def add(self, e_all: np.ndarray, e_grid: np.ndarray, e_corners: np.ndarray, seconds: float | None = None):
        """One pair's errors (valid pixels, valid 1/grid blocks, corners) and, for a timed method,
        its wall time."""
        self.all_sum, self.all_n = self.all_sum + float(e_all.sum()), self.all_n + e_all.size
        self.grid_sum, self.grid_n = self.grid_sum + float(e_grid.sum()), self.grid_n + e_grid.size
        self.corner_errors.append(e_corners)
        if seconds is not None:
            self.seconds.append(seconds)
        self.per_pair.append({"epe_all": mean_error(e_all), "epe_corners": mean_error(e_corners)})

    def summary(self) -> dict[str, Any]:
        """``epe_all`` (mean over all valid pixels of all pairs pooled), ``epe_corners``,
        ``epe_corners_median``, ``corners_within_1px`` (over all pairs' corners pooled),
        ``epe_quarter`` (pooled over valid 1/grid blocks), ``ms_per_pair`` (mean; NaN untimed)
        and ``per_pair`` (each pair's ``epe_all`` and ``epe_corners``).  NaN where nothing was
        measured."""
        ce = np.concatenate(self.corner_errors) if self.corner_errors else np.zeros(0)
        nan = float("nan")
        return {
            "epe_all": self.all_sum / self.all_n if self.all_n else nan,
            "epe_corners": mean_error(ce),
            "epe_corners_median": median_error(ce),
            "corners_within_1px": fraction_below(ce, CORNER_THRESHOLD_PX),
            "epe_quarter": self.grid_sum / self.grid_n if self.grid_n else nan,
            "ms_per_pair": 1e3 * float(np.mean(self.seconds)) if self.seconds else nan,
            "per_pair": self.per_pair,
        }
