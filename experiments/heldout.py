"""Held-out synthetic tracking: a tracker (shipped, or other CoarseFlowNet / refiner weights) beside
OpenCV KLT on data_gen datasets, from the ground-truth features of each sequence's first frame.

``python -m experiments.heldout --data data/eval2 data/eval_fast data/lowtex --out runs/heldout
[--flow-weights PATH] [--refiner NAME|PATH]`` writes ``results.json`` and ``results.md``: per
dataset, the mean over its sequences of ``kltnet_jax.eval.metrics.summarize`` (within 1 / 3 px,
last-interval median error, survival), every GT track scored while visible, a lost track a miss.

Expected (shipped tracker; ``python -m data_gen --out data/heldout_<set> --preset <set> --sequences 4
--frames 40 --seed 0`` for ``eval``, ``eval_fast``, ``lowtex``; 2026-12-24,
``experiments/results/heldout_border_2026-12-24/default_coarse_lk/``): within 1 px KLTNet
93.3 / 58.8 / 54.5%, OpenCV KLT 69.0 / 43.6 / 32.6%.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import tyro

from experiments._trackers import make_tracker, write_results

KEYS = ("prec@1px", "prec@3px", "median_last", "survival_final")


@dataclasses.dataclass(frozen=True)
class Args:
    data: tuple[Path, ...]
    """data_gen datasets (native layout)."""
    out: Path = Path("runs/heldout")
    refiner: str = "refiner"
    """Shipped refiner name or a ``.msgpack`` export (then with the shipped LK readout)."""
    flow_weights: Path | None = None
    """CoarseFlowNet weights (None: the shipped ones)."""
    coarse_lk: bool = True
    """``TrackerConfig.coarse_lk``."""
    klt: bool = True
    """Also OpenCV KLT (pyramidal LK, 21 px window, 3 levels)."""


def run(args: Args) -> dict:
    import data_gen as dg
    from kltnet_jax.eval import baselines, metrics

    tracker = make_tracker(args.refiner, args.flow_weights, args.coarse_lk)
    out: dict = {
        "refiner": args.refiner,
        "flow_weights": None if args.flow_weights is None else str(args.flow_weights),
        "sets": {},
    }
    for d in args.data:
        rows: dict[str, list[dict]] = {"kltnet": [], **({"klt": []} if args.klt else {})}
        for s in sorted(Path(d).glob("seq_*")):
            seq, gt = dg.load_sequence(s), dg.load_tracks(s)
            if gt.tracks.shape[1] == 0:
                continue
            r = tracker.track(seq.frames, gt.tracks[0])
            rows["kltnet"].append(metrics.summarize(r.tracks, r.valid, gt.tracks, gt.visible))
            if args.klt:
                k = baselines.klt_track(seq.frames, gt.tracks[0])
                rows["klt"].append(metrics.summarize(k.tracks, k.valid, gt.tracks, gt.visible))
        out["sets"][Path(d).name] = {
            name: {key: float(np.nanmean([x[key] for x in rs])) for key in KEYS} | {"sequences": len(rs)}
            for name, rs in rows.items()
        }
        print(Path(d).name, {n: round(v["prec@1px"], 4) for n, v in out["sets"][Path(d).name].items()}, flush=True)
    return out


def table(res: dict) -> str:
    lines = [
        "| set | tracker | sequences | within 1 px | within 3 px | last-interval median px | survival |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for name, rows in res["sets"].items():
        for t, v in rows.items():
            lines.append(
                f"| {name} | {t} | {v['sequences']} | {v['prec@1px']:.3f} | {v['prec@3px']:.3f} | "
                f"{v['median_last']:.2f} | {v['survival_final']:.3f} |"
            )
    return "\n".join(lines) + "\n"


def main() -> None:
    args = tyro.cli(Args)
    res = run(args)
    write_results(args.out, res, table(res))


if __name__ == "__main__":
    main()
