"""Front ends by name, for the VIO and the experiments: OpenCV KLT with VINS-Mono's loop, or the
online KLTNet tracker with a shipped refiner, an exported one, or the coarse flow alone.  Each has
``init(frame)`` / ``step(state, frame)`` returning a ``TrackerOutput``."""

from __future__ import annotations

from typing import Any


def make_frontend(tracker: str, refiner: str = "refiner", max_features: int = 150, min_distance: int = 30) -> Any:
    """The front end ``kltnet vio --tracker/--refiner`` names: OpenCV KLT with VINS-Mono's loop,
    or the online KLTNet tracker (a shipped refiner name, a ``.msgpack`` export, or ``coarse``)."""
    if tracker == "klt":
        from kltnet_jax.eval.baselines import KltFrontEnd

        return KltFrontEnd(max_features, min_distance=min_distance)
    from kltnet_jax.tracker import Tracker, TrackerConfig

    config = TrackerConfig(capacity=max_features, min_distance=min_distance)
    if refiner == "coarse":
        return Tracker.coarse_only(None, config)
    if refiner.endswith(".msgpack"):
        return Tracker.from_files(None, refiner, config)
    return Tracker.pretrained(refiner, config)
