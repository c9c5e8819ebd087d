"""The result every tracker returns (KLTNet, OpenCV KLT, coarse-only, dense-flow baselines)."""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class TrackResult:
    """Tracks of ``P`` points through ``T`` frames.

    Attributes:
        tracks: ``(T, P, 2)`` float32 pixel positions ``(x, y)``, pixel centres at integers.
            ``tracks[0]`` is the input ``points0``.  Entries where ``valid`` is False are the last
            position the tracker reported and carry no meaning.
        valid: ``(T, P)`` bool; once a track is lost it stays lost (no redetection offline).
        weights: ``(T, P, 2, 2)`` float32 confidence weights, dimensionless, for residuals in
            normalised image coordinates (how they are learned through triangulation); identity for
            trackers that predict none.  KLTNet's are divided by the training-set median scale.
    """

    tracks: np.ndarray
    valid: np.ndarray
    weights: np.ndarray

    def __post_init__(self):
        T, P = self.valid.shape
        if self.tracks.shape != (T, P, 2) or self.weights.shape != (T, P, 2, 2):
            raise ValueError(
                f"TrackResult: inconsistent shapes tracks {self.tracks.shape}, valid "
                f"{self.valid.shape}, weights {self.weights.shape}"
            )
