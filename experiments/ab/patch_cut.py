"""A/B of the tracker's patch cut in one process: ``extract_patches(method="taps")`` (the per-tap
gather, the cut before 2026-12-17) vs ``method="auto"`` (blocks at the tracker's 150 patches).

Both trackers are the shipped ``Tracker.pretrained()`` on the same synthetic 640x480 frames,
online with redetection; rounds alternate the order. Prints ms/frame per variant (min / median
of the rounds), their ratio, and the largest position difference between the two after 22
frames (the cut is the same maths, so only float32 rounding may differ).

    python -m experiments.ab.patch_cut [--rounds 6] [--frames 20]
"""

from __future__ import annotations

import argparse
import functools
import json

import jax
import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--out", default=None, help="optional JSON file for the numbers")
    args = ap.parse_args()

    import kltnet_jax.models._unroll as unroll
    import kltnet_jax.tracker as tracker_mod
    from experiments.ab.tracker_speed import time_online
    from kltnet_jax.bench.tracker import _frames
    from kltnet_jax.ops import extract_patches

    frames = _frames(480, 640, args.frames + 2)
    trackers = {}
    for name, method in (("taps", "taps"), ("auto", "auto")):
        cut = functools.partial(extract_patches, method=method)
        # The step is traced on its first call: patch the module globals until then.
        unroll.extract_patches = tracker_mod.extract_patches = cut
        tr = tracker_mod.Tracker.pretrained()
        state, _ = tr.init(frames[0])
        state, _ = tr.step(state, frames[1])
        jax.block_until_ready(state.positions)
        trackers[name] = tr
    unroll.extract_patches = tracker_mod.extract_patches = extract_patches

    def run(tr):
        return time_online(tr, frames)

    ms = {k: [] for k in trackers}
    for r in range(args.rounds):
        for k in ("taps", "auto") if r % 2 == 0 else ("auto", "taps"):
            ms[k].append(run(trackers[k])[0])
    _, a = run(trackers["taps"])
    _, b = run(trackers["auto"])
    both = a.valid & b.valid
    res = {
        "ms_per_frame": {k: {"min": min(v), "median": float(np.median(v))} for k, v in ms.items()},
        "ratio_taps_over_auto_median": float(np.median(ms["taps"]) / np.median(ms["auto"])),
        "ratio_taps_over_auto_min": min(ms["taps"]) / min(ms["auto"]),
        "max_position_diff_px": float(np.abs(a.positions[both] - b.positions[both]).max()) if both.any() else 0.0,
        "same_valid": bool((a.valid == b.valid).all()),
    }
    print(json.dumps(res, indent=1))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()
