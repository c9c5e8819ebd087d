"""What the tracking experiments share: the tracker an experiment names, and writing its results."""

from __future__ import annotations

import json
from pathlib import Path


def make_tracker(
    refiner: str = "refiner", flow_weights: Path | None = None, coarse_lk: bool = True, lk_readout: bool = True
):
    """A shipped refiner name, ``coarse_lk`` (the shipped readout with no learned part),
    ``klt_lk`` (OpenCV KLT's positions polished by the shipped readout: no CoarseFlowNet) or a
    ``.msgpack`` export (with the shipped LK readout fields when ``lk_readout``), on the shipped or
    the given CoarseFlowNet, ``TrackerConfig.coarse_lk`` as given."""
    from kltnet_jax.pretrained import pretrained_refiner
    from kltnet_jax.tracker import Tracker, TrackerConfig

    if refiner == "coarse_lk":
        return Tracker.coarse_lk(flow_weights, TrackerConfig(coarse_lk=coarse_lk))
    if refiner == "klt_lk":
        return KltLk()
    if refiner.endswith(".msgpack"):
        path, overrides = refiner, (pretrained_refiner("refiner")[1] if lk_readout else None)
    else:
        path, overrides = pretrained_refiner(refiner)
    return Tracker.from_files(
        flow_weights, path, TrackerConfig(coarse_lk=coarse_lk), refiner_overrides=overrides or None
    )


class KltLk:
    """``kltnet_jax.eval.baselines.klt_lk_track`` with ``Tracker.track``'s interface."""

    def track(self, frames, points0):
        from kltnet_jax.eval.baselines import klt_lk_track

        return klt_lk_track(frames, points0)


def write_results(out: Path, res: dict, table: str) -> None:
    """``out/results.json`` and ``out/results.md``; the table is printed too."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(res, indent=2) + "\n")
    (out / "results.md").write_text(table)
    print(table)
