"""Configs of ``kltnet eval-flow``: the command's options, where corners are measured, Farneback."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Literal

from data_gen import TrackConfig

_VINS = TrackConfig()


@dataclasses.dataclass(frozen=True)
class CornerConfig:
    """GFTT corners on frame 0 where the corner EPE is measured (defaults: data_gen's GT tracks)."""

    max_corners: int = _VINS.max_corners
    """Maximum corners per frame (VINS-Mono's max_cnt)."""
    quality: float = _VINS.quality
    """GFTT quality level."""
    min_distance: float = _VINS.min_distance
    """Minimum distance between corners, pixels."""
    block_size: int = _VINS.block_size
    """GFTT block size."""
    margin: int = _VINS.margin
    """Border (pixels) kept free of corners, as for tracks (a 31x31 patch fits)."""


@dataclasses.dataclass(frozen=True)
class FarnebackConfig:
    """``cv2.calcOpticalFlowFarneback`` parameters.

    OpenCV's documented example uses (0.5, 3, 15, 3, 5, 1.2); two more pyramid levels here so the
    coarsest level (1/32) sees the largest synthetic and stereo motions (tens of pixels) as a few
    pixels, and poly_n = 7 with poly_sigma = 1.5 as the OpenCV docs recommend for smoother flow.
    """

    pyr_scale: float = 0.5
    """Scale between pyramid levels."""
    levels: int = 5
    """Pyramid levels beyond the full-resolution image."""
    winsize: int = 15
    """Averaging window size."""
    iterations: int = 3
    """Iterations per pyramid level."""
    poly_n: int = 7
    """Pixel neighbourhood of the polynomial expansion."""
    poly_sigma: float = 1.5
    """Gaussian sigma of the polynomial expansion."""


@dataclasses.dataclass(frozen=True)
class FlowEvalConfig:
    """``kltnet eval-flow``: EPE of CoarseFlowNet, DIS and Farneback on held-out pairs."""

    data: Path
    """A data_gen dataset directory (held-out: the ``eval`` preset)."""
    weights: Path | None = None
    """CoarseFlowNet weights: an exported ``.msgpack``, or a run directory (its latest checkpoint,
    model config from its ``config.json``); None = the shipped weights."""
    iterations: int | None = None
    """Recurrent updates at test time; None = as trained (the weights' config)."""
    max_pairs: int = 60
    """Flow pairs evaluated (at most)."""
    pair_stride: int | None = None
    """Take every n-th pair over all sequences; None spreads ``max_pairs`` evenly over them all."""
    motorcycle: bool = True
    """Also evaluate the Middlebury motorcycle stereo pair (scikit-image)."""
    out: Path = Path("eval_flow.json")
    """JSON report; the markdown table is written beside it with suffix ``.md``."""
    corners: CornerConfig = CornerConfig()
    """Where the corner EPE is measured."""
    dis_preset: Literal["ultrafast", "fast", "medium"] = "medium"
    """OpenCV DIS preset."""
    farneback: FarnebackConfig = FarnebackConfig()
    """Farneback parameters."""
