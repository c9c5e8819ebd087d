"""The precision probes of :mod:`kltnet_jax.eval.probes` on trained weights, as one report
(``kltnet probe-refiner`` prints it and writes it as JSON and Markdown).

Data: an eval-preset dataset on disk (``--data``), or, without one, ``--sequences`` short
held-out sequences generated on the spot (eval textures, eval seed salt: never trained on).
The shifted-image probe uses photographs shipped with scikit-image (no download).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any, Literal

import numpy as np


@dataclasses.dataclass(frozen=True)
class ProbeConfig:
    """Which weights to probe, on what, and where the report goes."""

    refiner: str = "refiner"
    """A shipped refiner (``refiner``: R6 + LK readout, ``refiner_paper``: R6 as in the paper,
    ``refiner_fixed``, ``refiner_fixed_paper``, ``refiner[_fixed]_hessian``) or the path of an exported ``.msgpack``."""
    flow_weights: Path | None = None
    """CoarseFlowNet export (default: the shipped one)."""
    data: Path | None = None
    """Held-out dataset (``python -m data_gen --preset eval``); default: generate ``sequences``."""
    sequences: int = 2
    """Sequences used (the first ones of ``data``, or generated)."""
    frames: int = 30
    """Frames per sequence used by the one-step probe."""
    seed: int = 0
    """Base seed of generated sequences."""
    max_points: int = 150
    """Tracks per sequence for the patch probes."""
    shifts: tuple[float, ...] = (-3.0, -2.0, -1.0, -0.5, -0.25, 0.25, 0.5, 1.0, 2.0, 3.0)
    """Injected shifts of the gain curve, px."""
    image_shifts: tuple[float, ...] = (0.0, 0.5, 1.0, 2.0, 3.5, 5.0, 7.5, 10.0)
    """Exact shifts of the shifted-photograph probe, px (times (1, 0.5) in (x, y))."""
    images: tuple[str, ...] = ("astronaut", "coffee", "rocket")
    """scikit-image photographs for the shifted-image probe."""
    lk_iterations: int | None = None
    """Override the refiner's LK readout iterations (0: the paper's readout)."""
    lk_template: Literal["previous", "reference", "previous+reference", "joint"] | None = None
    """Override the LK template."""
    out: Path = Path("probe.json")
    """JSON report (a ``.md`` table is written beside it)."""


def _refiner(name: str) -> tuple[Path, dict[str, Any]]:
    from kltnet_jax.pretrained import PRETRAINED_REFINERS, pretrained_refiner

    if name in PRETRAINED_REFINERS:
        return pretrained_refiner(name)
    path = Path(name)
    if not path.exists():
        raise FileNotFoundError(
            f"--refiner {name}: neither a shipped refiner ({sorted(PRETRAINED_REFINERS)}) nor a file"
        )
    return path, {}


def _sequences(cfg: ProbeConfig) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """``(frames (T, H, W, 3) uint8, gt (T, P, 2), visible (T, P))`` per sequence."""
    import data_gen as dg

    out = []
    if cfg.data is not None:
        ds = dg.Dataset(cfg.data)
        if len(ds) == 0:
            raise ValueError(f"--data {cfg.data} holds no sequences")
        for i in range(min(cfg.sequences, len(ds))):
            tr = ds.tracks(i)
            out.append((ds.sequence(i).frames[: cfg.frames], tr.tracks[: cfg.frames], tr.visible[: cfg.frames]))
        return out
    dcfg = dg.preset("eval", frames=cfg.frames)
    for i in range(cfg.sequences):
        seq = dg.generate_sequence(dcfg.sequence, seed=np.random.SeedSequence([cfg.seed, dcfg.seed_salt, i]))
        gt = dg.compute_tracks(seq, dcfg.tracks)
        out.append((seq.frames, gt.tracks, gt.visible))
    return out


def _photo(name: str) -> np.ndarray:
    import skimage.data

    from kltnet_jax.ops import to_gray

    if not hasattr(skimage.data, name):
        raise ValueError(f"unknown scikit-image photograph {name!r}")
    img = np.asarray(getattr(skimage.data, name)())
    if img.ndim == 3:
        img = to_gray(np.ascontiguousarray(img[..., :3].astype(np.uint8)), "uint8")
    return img.astype(np.uint8)


def run_probes(cfg: ProbeConfig) -> dict[str, Any]:
    """All four probes plus the shifted-photograph probe; returns the report dict."""
    import jax
    import jax.numpy as jnp

    from kltnet_jax.eval import probes
    from kltnet_jax.ops import extract_patches, to_gray
    from kltnet_jax.tracker import Tracker

    path, overrides = _refiner(cfg.refiner)
    overrides.update(
        {k: v for k, v in (("lk_iterations", cfg.lk_iterations), ("lk_template", cfg.lk_template)) if v is not None}
    )
    t0 = time.perf_counter()
    tracker = Tracker.from_files(cfg.flow_weights, path, refiner_overrides=overrides or None)
    model, params = tracker.refiner, tracker.refiner_params
    refine = jax.jit(lambda *a: model.apply(params, *a))
    r = model.config.patch_size
    margin = (r - 1) // 2 + int(np.ceil(max(abs(s) for s in cfg.shifts))) + 2

    patches, shift_parts, steps = [], [], []
    for frames, gt, vis in _sequences(cfg):
        grays = np.asarray(to_gray(frames))
        H, W = grays.shape[1:]
        p = gt[0][vis[0]]
        inside = (p[:, 0] >= margin) & (p[:, 0] <= W - 1 - margin) & (p[:, 1] >= margin) & (p[:, 1] <= H - 1 - margin)
        p = p[inside][: cfg.max_points].astype(np.float32)
        if not len(p):
            continue  # a sequence without usable tracks has nothing to probe
        x, _ = extract_patches(jnp.asarray(grays[0]), jnp.asarray(p), r)
        patches.append(np.asarray(x))
        shift_parts.append((grays[0], p))
        flows = np.stack([np.asarray(tracker.flow.pair_flow(grays[j], grays[j + 1])) for j in range(len(grays) - 1)])
        u8 = np.stack([to_gray(f, "uint8") for f in frames])
        steps.append(
            probes.one_step_from_gt(
                refine, grays, u8, flows, gt, vis, flow_scale=tracker.flow.model.config.downsample, patch_size=r
            )
        )

    if not patches:
        raise ValueError("no probe sequence has a GT track of frame 0 inside the image")
    report: dict[str, Any] = {"identical": probes.identical_triplets(refine, np.concatenate(patches))}
    # The gain curve over sequences: the median of the per-sequence values.
    per = [probes.shift_response(refine, im, pt, cfg.shifts, r) for im, pt in shift_parts]
    report["shift"] = {k: float(np.median([d[k] for d in per])) for k in per[0]}
    steps = [s for s in steps if s["n"] > 0]
    if not steps:
        raise ValueError("no probe sequence has a GT track visible in consecutive frames")
    n = np.array([s["n"] for s in steps])
    report["one_step"] = {
        k: float(np.sum([s[k] * s["n"] for s in steps]) / max(n.sum(), 1)) for k in steps[0] if k != "n"
    }
    report["one_step"]["n"] = float(n.sum())
    report["one_step"]["note"] = "sequence-weighted mean of per-sequence medians"

    def track(frames, pts):
        # Padded to a fixed count: one compilation serves every shift and photograph.
        n = len(pts)
        padded = np.concatenate([pts, np.repeat(pts[:1], 100 - n, axis=0)]) if n < 100 else pts
        return tracker.track(frames, padded).tracks[1][:n]

    report["shifted_image"] = {name: probes.shifted_image(track, _photo(name), cfg.image_shifts) for name in cfg.images}
    report["meta"] = {
        "refiner": str(cfg.refiner),
        "refiner_config": dataclasses.asdict(model.config),
        "flow_weights": str(cfg.flow_weights or "shipped"),
        "data": str(cfg.data or f"generated eval x{cfg.sequences}, seed {cfg.seed}"),
        "wall_s": time.perf_counter() - t0,
        "backend": jax.default_backend(),
    }
    return report


def format_report(rep: dict[str, Any]) -> str:
    """Markdown tables of :func:`run_probes`' report."""
    i, o = rep["identical"], rep["one_step"]
    lines = [
        "| probe | value | goal |",
        "|---|---:|---|",
        f"| identical triplets: median offset | {i['median']:.3f} px | <= 0.05 |",
        f"| zero-shift scatter x / y | {i['std_x']:.3f} / {i['std_y']:.3f} px | <= 0.1 |",
        f"| one step from GT: coarse / refined / OpenCV LK | {o['coarse']:.3f} / {o['refined']:.3f} / "
        f"{o['klt']:.3f} px | refined <= coarse, <= 0.15 |",
    ]
    sh = rep["shift"]
    shifts = sorted({float(k.split("@")[1].split("/")[0]) for k in sh})
    lines += [
        "",
        "| injected shift (px) | " + " | ".join(f"{s:g}" for s in shifts) + " |",
        "|---|" + "---:|" * len(shifts),
    ]
    for a in ("x", "y"):
        lines.append(f"| gain {a} | " + " | ".join(f"{sh[f'{a}@{s:g}/gain']:.2f}" for s in shifts) + " |")
        lines.append(f"| residual {a} (px) | " + " | ".join(f"{sh[f'{a}@{s:g}/residual']:.3f}" for s in shifts) + " |")
    for name, d in rep["shifted_image"].items():
        ss = sorted({float(k.split("@")[1].split("/")[0]) for k in d if "@" in k})
        lines += [
            "",
            f"| {name} ({int(d['n'])} corners), exact shift (px) | " + " | ".join(f"{s:g}" for s in ss) + " |",
            "|---|" + "---:|" * len(ss),
        ]
        for m in ("kltnet", "klt"):
            lines.append(f"| {m} median error (px) | " + " | ".join(f"{d[f'{m}@{s:g}']:.3f}" for s in ss) + " |")
    return "\n".join(lines)
