"""Stage-1 evaluation: CoarseFlowNet end-point error beside OpenCV's DIS and Farneback flow.

Units and conventions (DESIGN.md): pixel centres at integer ``(x, y)``; every EPE reported here
is in **full-resolution pixels**.

- ``epe_all``: CoarseFlowNet predicts flow at 1/4 resolution in 1/4-resolution pixels.  It is
  upsampled to full resolution by bilinear interpolation with the pixel-centre convention (a
  full-resolution pixel ``x`` sits at ``(x + 0.5) / 4 - 0.5`` on the 1/4 grid, edge values
  beyond the outer 1/4 centres) and multiplied by 4 -- the same rule as
  :func:`kltnet_jax.models.sparse_flow`, so a user sampling the flow at a point sees these
  numbers.  DIS and Farneback are full resolution already.  The mean is over every valid GT
  pixel of every pair pooled (a pair with more valid pixels weighs more).
- ``epe_corners``: at GFTT corners of frame 0 (VINS-Mono's detector settings, integer pixel
  positions) whose GT is valid; mean and median pooled over all pairs' corners.  This is what a
  tracker initialised from the flow sees.
- ``epe_quarter``: both prediction and GT reduced to the 1/4 grid by 4x4 block means (a block is
  valid when all 16 GT pixels are, as in training), reported times 4 -- comparable to the
  ``epe`` in stage-1 training metrics; for CoarseFlowNet this is its raw output.
- ``gt_quarter`` (a row, not a method): the GT flow itself reduced to the 1/4 grid (mean of each
  4x4 block's valid pixels; blocks without any take the nearest block's value) and upsampled by
  the rule above: the error of a 1/4-resolution output equal to its block-averaged target.  Not a
  strict lower bound (another 1/4 grid could upsample slightly better), but it shows how close a
  1/4 output can get, which a comparison with full-resolution DIS has to be read against.
- ``ms_per_pair``: wall time from the two uint8 RGB frames to the method's native output, after
  one untimed warm-up call per image size (CoarseFlowNet: jit-compiled, float grayscale in, 1/4
  output, host transfers included; OpenCV: uint8 grayscale in, full resolution out).  Upsampling
  to full resolution is not counted.  The CPU may be shared with training runs: indicative only.

The real pair is the Middlebury 2014 "motorcycle" stereo pair shipped in scikit-image
(``skimage.data.stereo_motorcycle``: left, right, left disparity).  A left pixel ``(x, y)`` with
disparity ``d`` appears at ``(x - d, y)`` in the right image, so the GT flow left -> right is
``(-d, 0)`` (checked against DIS in the tests: the opposite sign gives ~70 px EPE).  Pixels with
non-finite disparity (occluded / unknown) are invalid.  The pair is cropped (not resized, which
would alter the GT) at the top-left to multiples of 16.  Disparities reach ~60 px: motion far
larger than in the synthetic training pairs, reported as measured.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
from jaxtyping import Bool, Float, UInt8
from kltnet_jax.io import jsonable
from kltnet_jax.ops import to_gray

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


# --------------------------------------------------------------------------------------------
# Per-pair pieces (numpy)


def upsample_flow(
    flow_quarter: Float[np.ndarray, "h w 2"], shape: tuple[int, int], scale: int = 4
) -> Float[np.ndarray, "H W 2"]:
    """1/``scale`` flow in 1/``scale`` pixels -> full-resolution ``shape`` in full-resolution pixels.

    cv2.resize's bilinear mode maps output pixel ``x`` to input ``(x + 0.5) / scale - 0.5`` and
    replicates the border: the pixel-centre convention of :func:`kltnet_jax.models.sparse_flow`.
    The grid may be larger than ``shape`` (frames padded at the bottom/right); it is cropped.
    """
    h, w = flow_quarter.shape[:2]
    up = cv2.resize(np.asarray(flow_quarter, np.float32), (w * scale, h * scale), interpolation=cv2.INTER_LINEAR)
    return up[: shape[0], : shape[1]] * scale


def block_flow(
    flow: Float[np.ndarray, "H W 2"], valid: Bool[np.ndarray, "H W"], scale: int = 4
) -> tuple[Float[np.ndarray, "h w 2"], Bool[np.ndarray, "h w"]]:
    """Full-resolution flow to the 1/``scale`` grid (block means, 1/``scale`` pixels), as training."""
    from kltnet_jax.train.flow import quarter_flow

    return quarter_flow(flow, valid, scale)


def quarter_floor_flow(
    flow: Float[np.ndarray, "H W 2"], valid: Bool[np.ndarray, "H W"], scale: int = 4
) -> Float[np.ndarray, "h w 2"]:
    """A 1/``scale`` grid for ``flow`` (in 1/``scale`` pixels): each block's mean over its valid
    pixels; blocks with none take the value of the nearest block that has some (the
    upsampler interpolates across them, so they must not be left at 0).  The grid covers
    ``ceil(H / scale) x ceil(W / scale)`` blocks, as a frame padded to a multiple of ``scale``."""
    from scipy import ndimage

    H, W = valid.shape
    h, w = -(-H // scale), -(-W // scale)
    f = np.zeros((h * scale, w * scale, 2), np.float64)
    v = np.zeros((h * scale, w * scale), np.float64)
    ok = valid & np.all(np.isfinite(flow), axis=-1)
    f[:H, :W] = np.where(ok[..., None], flow, 0.0)
    v[:H, :W] = ok
    sums = f.reshape(h, scale, w, scale, 2).sum(axis=(1, 3))
    counts = v.reshape(h, scale, w, scale).sum(axis=(1, 3))
    q = sums / np.maximum(counts, 1)[..., None] / scale
    empty = counts == 0
    if empty.all():
        return np.zeros((h, w, 2), np.float32)
    if empty.any():
        _, (iy, ix) = ndimage.distance_transform_edt(empty, return_indices=True)
        q = q[iy, ix]
    return q.astype(np.float32)


def gftt_corners(gray: UInt8[np.ndarray, "H W"], cfg: CornerConfig = CornerConfig()) -> Float[np.ndarray, "P 2"]:
    """GFTT corners ``(x, y)`` at integer pixel centres, ``cfg.margin`` px away from the border."""
    H, W = gray.shape
    mask = np.zeros((H, W), np.uint8)
    m = cfg.margin
    mask[m : H - m, m : W - m] = 1
    pts = cv2.goodFeaturesToTrack(
        np.ascontiguousarray(gray), maxCorners=cfg.max_corners, qualityLevel=cfg.quality,
        minDistance=cfg.min_distance, mask=mask, blockSize=cfg.block_size,
    )
    return np.zeros((0, 2), np.float32) if pts is None else pts.reshape(-1, 2).astype(np.float32)


def endpoint_errors(
    flow: Float[np.ndarray, "H W 2"], flow_gt: Float[np.ndarray, "H W 2"], valid: Bool[np.ndarray, "H W"]
) -> Float[np.ndarray, " N"]:
    """``|flow - flow_gt|_2`` at the valid pixels (row-major order)."""
    d = np.asarray(flow, np.float64)[valid] - np.asarray(flow_gt, np.float64)[valid]
    return np.sqrt(np.sum(d * d, axis=-1))


def corner_errors(
    flow: Float[np.ndarray, "H W 2"], flow_gt: Float[np.ndarray, "H W 2"], valid: Bool[np.ndarray, "H W"],
    corners: Float[np.ndarray, "P 2"],
) -> Float[np.ndarray, " Q"]:
    """EPE at the corners whose GT is valid (corners sit at pixel centres, so no interpolation)."""
    xi = np.rint(corners[:, 0]).astype(np.int64)
    yi = np.rint(corners[:, 1]).astype(np.int64)
    ok = valid[yi, xi]
    d = np.asarray(flow, np.float64)[yi[ok], xi[ok]] - np.asarray(flow_gt, np.float64)[yi[ok], xi[ok]]
    return np.sqrt(np.sum(d * d, axis=-1))


def to_gray_u8(img: np.ndarray) -> UInt8[np.ndarray, "H W"]:
    return np.ascontiguousarray(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if img.ndim == 3 else img)


def to_gray_f32(img: np.ndarray) -> Float[np.ndarray, "H W"]:
    """BT.601 luma in [0, 1] without rounding: what the model sees in training and the tracker."""
    return to_gray(np.asarray(img))


_DIS_PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}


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
        np.ascontiguousarray(gray0), np.ascontiguousarray(gray1), None,
        cfg.pyr_scale, cfg.levels, cfg.winsize, cfg.iterations, cfg.poly_n, cfg.poly_sigma, 0,
    )


def motorcycle_pair(
    crop_multiple: int = 16,
) -> tuple[UInt8[np.ndarray, "H W 3"], UInt8[np.ndarray, "H W 3"], Float[np.ndarray, "H W 2"], Bool[np.ndarray, "H W"]]:
    """Middlebury motorcycle (left, right, GT flow left -> right in full-resolution pixels, valid).

    GT flow is ``(-disparity, 0)``: the left pixel ``(x, y)`` appears at ``(x - d, y)`` on the
    right.  Cropped at the top-left to multiples of ``crop_multiple`` (500x741 -> 496x736).
    """
    import skimage.data

    left, right, disp = skimage.data.stereo_motorcycle()
    H = disp.shape[0] // crop_multiple * crop_multiple
    W = disp.shape[1] // crop_multiple * crop_multiple
    left, right, disp = left[:H, :W], right[:H, :W], disp[:H, :W].astype(np.float32)
    valid = np.isfinite(disp)
    flow = np.zeros((H, W, 2), np.float32)
    flow[..., 0] = np.where(valid, -disp, 0.0)
    return np.ascontiguousarray(left), np.ascontiguousarray(right), flow, valid


# --------------------------------------------------------------------------------------------
# Methods: each maps (frame0, frame1) uint8 to (flow, scale): flow in 1/scale-resolution pixels.

Method = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, int]]


def load_flow_predictor(weights: Path | None):
    """A :class:`~kltnet_jax.pretrained.FlowPredictor` and a description of where it came from."""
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
    config = CoarseFlowConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in model_cfg.items() if k in fields})
    # Pin the step so that the description names the checkpoint actually loaded while training
    # may be writing newer ones.
    with RunCheckpoints(run, read_only=True) as ckpts:
        step = ckpts.latest_step()
    if step is None:
        raise FileNotFoundError(f"no checkpoints in run directory {run}")
    params = load_params(run, step=step)
    return FlowPredictor(CoarseFlowNet(config), params), {"source": "checkpoint", "path": str(run), "step": int(step)}


def make_methods(cfg: FlowEvalConfig, predictor) -> dict[str, Method]:
    def kltnet(f0, f1):
        return np.asarray(predictor.pair_flow(to_gray_f32(f0), to_gray_f32(f1))), predictor.model.config.downsample

    return {
        "kltnet": kltnet,
        "dis": lambda f0, f1: (dis_flow(to_gray_u8(f0), to_gray_u8(f1), cfg.dis_preset), 1),
        "farneback": lambda f0, f1: (farneback_flow(to_gray_u8(f0), to_gray_u8(f1), cfg.farneback), 1),
    }


# --------------------------------------------------------------------------------------------
# Accumulation over pairs


class _Tally:
    """Pooled error sums of one method over pairs."""

    def __init__(self):
        self.all_sum, self.all_n = 0.0, 0
        self.q_sum, self.q_n = 0.0, 0
        self.corner_errors: list[np.ndarray] = []
        self.seconds: list[float] = []
        self.per_pair: list[dict[str, float]] = []

    def add(self, e_all: np.ndarray, e_quarter: np.ndarray, e_corners: np.ndarray, seconds: float | None = None):
        """One pair's errors (full-resolution px) and, for a timed method, its wall time."""
        self.all_sum, self.all_n = self.all_sum + float(e_all.sum()), self.all_n + e_all.size
        self.q_sum, self.q_n = self.q_sum + float(e_quarter.sum()), self.q_n + e_quarter.size
        self.corner_errors.append(e_corners)
        if seconds is not None:
            self.seconds.append(seconds)
        self.per_pair.append({
            "epe_all": float(e_all.mean()) if e_all.size else float("nan"),
            "epe_corners": float(e_corners.mean()) if e_corners.size else float("nan"),
        })

    def summary(self) -> dict[str, Any]:
        ce = np.concatenate(self.corner_errors) if self.corner_errors else np.zeros(0)
        nan = float("nan")
        return {
            "epe_all": self.all_sum / self.all_n if self.all_n else nan,
            "epe_corners": float(ce.mean()) if ce.size else nan,
            "epe_corners_median": float(np.median(ce)) if ce.size else nan,
            "corners_within_1px": float(np.mean(ce < 1.0)) if ce.size else nan,
            "epe_quarter": self.q_sum / self.q_n if self.q_n else nan,
            "ms_per_pair": 1e3 * float(np.mean(self.seconds)) if self.seconds else nan,
            "per_pair": self.per_pair,
        }


def evaluate_pairs(methods: dict[str, Method], pairs, corner_cfg: CornerConfig) -> dict[str, Any]:
    """``pairs`` yields (frame0, frame1, flow_gt full-res px, valid); one warm-up call per method
    and image size is made and not timed.  Besides ``methods`` the result holds ``gt_quarter``,
    the block-averaged GT scored as a 1/4 output (module docstring; no time)."""
    tallies = {name: _Tally() for name in methods}
    floor = _Tally()
    warmed: set[tuple[str, tuple[int, ...]]] = set()
    n_pairs = n_pixels = n_corners = 0
    max_gt = gt_sum = 0.0
    for f0, f1, gt, valid in pairs:
        H, W = valid.shape
        corners = gftt_corners(to_gray_u8(f0), corner_cfg)
        gt_q, valid_q = block_flow(gt, valid)
        n_pairs += 1
        n_pixels += int(valid.sum())
        n_corners += int(valid[np.rint(corners[:, 1]).astype(int), np.rint(corners[:, 0]).astype(int)].sum())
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
            # A 1/4-resolution method is scored on its own grid, not on a re-blocked upsampling.
            q = flow[: H // 4, : W // 4] if scale == 4 else block_flow(full, np.ones((H, W), bool))[0]
            tallies[name].add(
                endpoint_errors(full, gt, valid),
                endpoint_errors(q, gt_q, valid_q[: q.shape[0], : q.shape[1]]) * 4,
                corner_errors(full, gt, valid, corners),
                dt,
            )
        gq = quarter_floor_flow(gt, valid)
        up = upsample_flow(gq, (H, W), 4)
        floor.add(
            endpoint_errors(up, gt, valid),
            endpoint_errors(gq[: H // 4, : W // 4], gt_q, valid_q) * 4,
            corner_errors(up, gt, valid, corners),
        )
    return {
        "pairs": n_pairs,
        "valid_pixels": n_pixels,
        "corners": n_corners,
        "max_gt_flow": max_gt,
        # The EPE of predicting zero flow: how much there is to get right.
        "mean_gt_flow": gt_sum / n_pixels if n_pixels else float("nan"),
        "methods": {name: t.summary() for name, t in tallies.items()},
        "gt_quarter": floor.summary(),
    }


def select_pairs(n: int, max_pairs: int, stride: int | None) -> list[int]:
    """Pair indices: every ``stride``-th (or ``max_pairs`` spread evenly over ``n``), at most ``max_pairs``."""
    if n == 0 or max_pairs <= 0:
        return []
    if stride is None:
        stride = max(1, n // max_pairs)
    if stride < 1:
        raise ValueError(f"pair_stride must be >= 1, got {stride}")
    return list(range(0, n, stride))[:max_pairs]


def _synthetic_pairs(ds, ks):
    for k in ks:
        p = ds.flow_pair(k)
        yield p.frame0, p.frame1, p.flow, p.valid


# --------------------------------------------------------------------------------------------
# Report


_COLUMNS = [
    ("epe_all", "EPE all px"),
    ("epe_corners", "EPE corners"),
    ("epe_corners_median", "median corners"),
    ("corners_within_1px", "corners < 1 px"),
    ("epe_quarter", "EPE 1/4 grid"),
    ("ms_per_pair", "ms/pair"),
]
_LABELS = {
    "kltnet": "CoarseFlowNet", "dis": "OpenCV DIS", "farneback": "Farneback",
    "gt_quarter": "GT block means at 1/4 res., upsampled",
}


def format_markdown(result: dict[str, Any]) -> str:
    """The report as a markdown table (one row per data set and method)."""
    w = result["weights"]
    src = f"checkpoint step {w['step']} of {w['path']}" if w["source"] == "checkpoint" else w["path"]
    lines = [
        f"CoarseFlowNet weights: {src}, {w['iterations']} update iterations; "
        f"DIS preset {result['config']['dis_preset']}. "
        "EPE in full-resolution pixels (corners: GFTT on frame 0, valid GT).",
        "",
    ]
    for key, title in (("synthetic", "held-out synthetic"), ("motorcycle", "Middlebury motorcycle")):
        if key not in result:
            continue
        r = result[key]
        lines.append(
            f"- {title}: {r['pairs']} pair(s) at {r['size'][1]}x{r['size'][0]}, {r['valid_pixels']} valid px, "
            f"{r['corners']} corners, GT flow mean {r['mean_gt_flow']:.2f} px (= EPE of zero flow), "
            f"largest {r['max_gt_flow']:.1f} px"
        )
    lines += ["", "| data | method | " + " | ".join(c[1] for c in _COLUMNS) + " |",
              "|---|---|" + "---:|" * len(_COLUMNS)]
    for key, title in (("synthetic", "synthetic"), ("motorcycle", "motorcycle")):
        if key not in result:
            continue
        rows = dict(result[key]["methods"])
        if "gt_quarter" in result[key]:
            rows["gt_quarter"] = result[key]["gt_quarter"]
        for name, m in rows.items():
            cells = []
            for col, _ in _COLUMNS:
                v = m[col]
                if v is None:  # NaN in JSON: nothing to average (no valid pixels or corners)
                    cells.append("n/a")
                elif col == "corners_within_1px":
                    cells.append(f"{100 * v:.0f}%")
                elif col == "ms_per_pair":
                    cells.append(f"{v:.1f}")
                else:  # the 1/4 floor can be ~0.001 px: keep it distinguishable from exact 0
                    cells.append(f"{v:.2f}" if v >= 0.01 or v == 0 else f"{v:.1e}")
            lines.append(f"| {title} | {_LABELS.get(name, name)} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def evaluate_flow(cfg: FlowEvalConfig, *, predictor=None) -> dict[str, Any]:
    """Evaluate on ``cfg.data`` (and the motorcycle pair); print the table, write JSON + markdown.

    Returns ``{"config", "weights", "machine", "synthetic", "motorcycle"?}``; each data entry has
    ``pairs``, ``size`` (H, W), ``valid_pixels``, ``corners`` (with valid GT), ``max_gt_flow``,
    ``mean_gt_flow`` (over valid pixels: the EPE of zero flow) and ``methods`` ->
    ``kltnet`` / ``dis`` / ``farneback`` -> ``epe_all``, ``epe_corners``, ``epe_corners_median``,
    ``corners_within_1px``, ``epe_quarter`` (full-resolution pixels; see the module docstring),
    ``ms_per_pair`` and ``per_pair`` (``epe_all``, ``epe_corners`` per pair), and ``gt_quarter``
    with the same keys (the block-averaged GT as a 1/4 output; ``ms_per_pair`` None).  ``predictor``
    overrides ``cfg.weights`` (tests pass a randomly initialised model).
    """
    import data_gen
    from kltnet_jax.io import machine_info

    if predictor is None:
        predictor, wdesc = load_flow_predictor(cfg.weights)
    else:
        wdesc = {"source": "given", "path": "<FlowPredictor passed in>"}
    if cfg.iterations is not None:
        predictor = predictor.with_iterations(cfg.iterations)
    wdesc["iterations"] = predictor.model.config.iterations
    methods = make_methods(cfg, predictor)
    result: dict[str, Any] = {
        "config": dataclasses.asdict(cfg),
        "weights": wdesc,
        "machine": machine_info(),
    }
    ds = data_gen.Dataset(cfg.data)
    ks = select_pairs(ds.num_flow_pairs, cfg.max_pairs, cfg.pair_stride)
    if not ks:
        raise ValueError(f"{cfg.data} holds no flow pairs to evaluate")
    first = ds.flow_pair(ks[0])
    result["synthetic"] = {
        "pair_indices": ks,
        "size": list(first.valid.shape),
        **evaluate_pairs(methods, _synthetic_pairs(ds, ks), cfg.corners),
    }
    if cfg.motorcycle:
        left, right, gt, valid = motorcycle_pair(predictor.model.config.stride)
        result["motorcycle"] = {"size": list(valid.shape), **evaluate_pairs(methods, [(left, right, gt, valid)], cfg.corners)}
    result = jsonable(result, strict=True)
    text = format_markdown(result)
    print(text)
    cfg.out.parent.mkdir(parents=True, exist_ok=True)
    cfg.out.write_text(json.dumps(result, indent=1))
    cfg.out.with_suffix(".md").write_text(text)
    return result
