"""The flow methods compared by ``kltnet eval-flow``: CoarseFlowNet and OpenCV's DIS and
Farneback, plus the GFTT corners where the corner EPE is measured.

A :data:`Method` maps two uint8 RGB frames to ``(flow, scale)``: flow from the first frame to the
second on the 1/``scale`` grid, in 1/``scale``-resolution pixels (CoarseFlowNet: the model's
``downsample``; OpenCV: 1, full resolution).
"""

from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np
from jaxtyping import Float, UInt8

from kltnet_jax.ops import to_gray

from ._config import CornerConfig, FarnebackConfig, FlowEvalConfig

Method = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, int]]

_DIS_PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}


def gftt_corners(gray: UInt8[np.ndarray, "H W"], cfg: CornerConfig = CornerConfig()) -> Float[np.ndarray, "P 2"]:
    """GFTT corners ``(x, y)`` at integer pixel centres, ``cfg.margin`` px away from the border."""
    H, W = gray.shape
    mask = np.zeros((H, W), np.uint8)
    m = cfg.margin
    mask[m : H - m, m : W - m] = 1
    pts = cv2.goodFeaturesToTrack(
        np.ascontiguousarray(gray),
        maxCorners=cfg.max_corners,
        qualityLevel=cfg.quality,
        minDistance=cfg.min_distance,
        mask=mask,
        blockSize=cfg.block_size,
    )
    return np.zeros((0, 2), np.float32) if pts is None else pts.reshape(-1, 2).astype(np.float32)


def dis_flow(
    gray0: UInt8[np.ndarray, "H W"], gray1: UInt8[np.ndarray, "H W"], preset: str = "medium"
) -> Float[np.ndarray, "H W 2"]:
    """OpenCV DIS flow from ``gray0`` to ``gray1``, full-resolution pixels."""
    dis = cv2.DISOpticalFlow_create(_DIS_PRESETS[preset])
    return dis.calc(np.ascontiguousarray(gray0), np.ascontiguousarray(gray1), None)


def farneback_flow(
    gray0: UInt8[np.ndarray, "H W"], gray1: UInt8[np.ndarray, "H W"], cfg: FarnebackConfig = FarnebackConfig()
) -> Float[np.ndarray, "H W 2"]:
    """OpenCV Farneback flow from ``gray0`` to ``gray1``, full-resolution pixels."""
    return cv2.calcOpticalFlowFarneback(
        np.ascontiguousarray(gray0),
        np.ascontiguousarray(gray1),
        None,
        cfg.pyr_scale,
        cfg.levels,
        cfg.winsize,
        cfg.iterations,
        cfg.poly_n,
        cfg.poly_sigma,
        0,
    )


def make_methods(cfg: FlowEvalConfig, predictor) -> dict[str, Method]:
    """``kltnet`` (``predictor``, a :class:`~kltnet_jax.pretrained.FlowPredictor`, on float
    grayscale as in training), ``dis`` and ``farneback`` (uint8 grayscale, as OpenCV converts it)."""

    def kltnet(f0, f1):
        flow = predictor.pair_flow(to_gray(np.asarray(f0)), to_gray(np.asarray(f1)))
        return np.asarray(flow), predictor.model.config.downsample

    gray = lambda f: to_gray(np.asarray(f), "uint8")
    return {
        "kltnet": kltnet,
        "dis": lambda f0, f1: (dis_flow(gray(f0), gray(f1), cfg.dis_preset), 1),
        "farneback": lambda f0, f1: (farneback_flow(gray(f0), gray(f1), cfg.farneback), 1),
    }
