"""`kltnet demo`: the front door.  Generates a short held-out synthetic sequence, tracks its
GFTT features with the shipped KLTNet weights and with OpenCV KLT, prints the comparison and writes
a precision-curve PNG, a temporal box plot, a metrics JSON and a rerun recording.

Everything runs from the installed package: data come from data_gen (evaluation textures and a
seed salt never used for training), weights from ``kltnet_jax/weights``.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np


@dataclasses.dataclass(frozen=True)
class DemoConfig:
    """What the demo generates, tracks and writes."""

    out: Path = Path("kltnet_demo")
    """Output directory (created)."""
    frames: int = 60
    """Sequence length."""
    width: int = 640
    """Frame width (multiple of 16 keeps the flow net unpadded)."""
    height: int = 480
    """Frame height."""
    seed: int = 7
    """Seed of the generated evaluation sequence."""
    max_features: int = 150
    """GFTT features detected in frame 0 (VINS-Mono's MAX_CNT)."""
    recording: bool = True
    """Write ``demo.rrd`` (rerun) beside the figures."""
    refiner: str = "refiner"
    """Shipped refiner (``kltnet_jax.pretrained.PRETRAINED_REFINERS``): ``refiner`` (R6 weights, LK
    readout), ``refiner_paper`` (R6, the paper's readout), ``refiner_fixed``, ``refiner_fixed_paper``,
    ``refiner[_fixed]_hessian``."""


def run_demo(cfg: DemoConfig) -> dict:
    import data_gen as dg
    from kltnet_jax._compile_cache import compile_counts
    from kltnet_jax.eval import baselines, metrics
    from kltnet_jax.tracker import Tracker
    from kltnet_jax.viz import precision_curve_figure, save_figure, temporal_boxplot_figure, write_recording

    if cfg.frames < 6:
        # The temporal box plot splits the scored frames 1..T-1 into five intervals.
        raise SystemExit(f"kltnet demo: --frames must be at least 6, got {cfg.frames}")
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    dcfg = dg.preset("eval", frames=cfg.frames, width=cfg.width, height=cfg.height)
    seq = dg.generate_sequence(dcfg.sequence, seed=np.random.SeedSequence([cfg.seed, dcfg.seed_salt]))
    tcfg = dataclasses.replace(dcfg.tracks, max_corners=cfg.max_features)
    gt = dg.compute_tracks(seq, tcfg)
    t_gen = time.perf_counter() - t0
    p0 = gt.tracks[0]

    counts0 = compile_counts()
    tracker = Tracker.pretrained(cfg.refiner)
    t1 = time.perf_counter()
    tracker.track(seq.frames, p0)  # compiles (or loads from the cache) for this (H, W, P): kept out of the timing
    t_compile = time.perf_counter() - t1
    counts = {k: v - counts0[k] for k, v in compile_counts().items()}
    t1 = time.perf_counter()
    res_net = tracker.track(seq.frames, p0)
    ms_net = 1e3 * (time.perf_counter() - t1) / (len(seq) - 1)
    t1 = time.perf_counter()
    res_klt = baselines.klt_track(seq.frames, p0)
    ms_klt = 1e3 * (time.perf_counter() - t1) / (len(seq) - 1)

    results = {}
    curves, errs = {}, {}
    for name, res, ms in (("KLTNet", res_net, ms_net), ("OpenCV KLT", res_klt, ms_klt)):
        summ = metrics.summarize(res.tracks, res.valid, gt.tracks, gt.visible)
        summ["ms_per_frame"] = ms
        results[name] = summ
        e = metrics.tracking_errors(res.tracks, res.valid, gt.tracks, gt.visible)
        errs[name] = e
        curves[name] = metrics.precision_curve(e)

    save_figure(
        precision_curve_figure(curves, title="Tracking precision (held-out synthetic)"), out / "precision_curve.png"
    )
    save_figure(temporal_boxplot_figure(errs), out / "temporal_error.png")
    if cfg.recording:
        write_recording(
            out / "demo.rrd",
            seq.frames,
            res_net,
            gt=gt.tracks,
            gt_visible=gt.visible,
            K=seq.K,
            T_world_cam=seq.T_world_cam,
            points_world=gt.points_world,
        )
    meta = {
        "config": {k: str(v) for k, v in dataclasses.asdict(cfg).items()},
        "generation_s": t_gen,
        "compile_s": t_compile,
        "compilation": counts,
        "n_frames": len(seq),
        "results": results,
    }
    (out / "metrics.json").write_text(json.dumps(meta, indent=2))
    print(format_table(results))
    print(
        f"\n{len(seq)} frames {cfg.width}x{cfg.height}, {results['KLTNet']['n_tracks']} evaluated tracks; "
        f"generation {t_gen:.1f} s, first call {t_compile:.1f} s ({counts['compiled']} programs compiled, "
        f"{counts['cache_hits']} loaded from the compilation cache)"
    )
    print(
        f"wrote {out}/precision_curve.png, temporal_error.png, metrics.json" + (", demo.rrd" if cfg.recording else "")
    )
    return meta


def format_table(results: dict[str, dict]) -> str:
    cols = [
        ("prec@1px", "<1px"),
        ("prec@2px", "<2px"),
        ("prec@3px", "<3px"),
        ("prec@5px", "<5px"),
        ("median_first", "median first"),
        ("median_last", "median last"),
        ("survival_final", "survival"),
        ("ms_per_frame", "ms/frame"),
    ]
    head = "| method | " + " | ".join(c[1] for c in cols) + " |"
    lines = [head, "|" + "---|" * (len(cols) + 1)]
    for name, r in results.items():
        vals = []
        for k, _ in cols:
            v = r.get(k, float("nan"))
            vals.append(f"{100 * v:.1f}%" if k.startswith("prec") or k == "survival_final" else f"{v:.2f}")
        lines.append(f"| {name} | " + " | ".join(vals) + " |")
    return "\n".join(lines)
