"""Warm tracker speed through the public API only, so that two code versions can be compared in
interleaved processes (the VM's spread between processes is larger than most changes):

    git worktree add /tmp/base <commit>
    for r in 1 2 3 4 5 6; do
      PYTHONPATH=/tmp/base python experiments/ab/tracker_speed.py    # the other version's kltnet_jax
      python experiments/ab/tracker_speed.py
    done

Prints one JSON line: ms/frame online (``init``/``step``, redetection on, capacity 150) and
offline (``Tracker.track`` of 150 GFTT points), 640x480 synthetic frames, median of 3 runs.
"""

from __future__ import annotations

import json
import time

import cv2
import jax
import numpy as np


def time_online(tr, frames):
    """ms/frame of ``init`` + ``step`` over ``frames`` after the first two (compile, warm-up),
    and the last step's output."""
    state, _ = tr.init(frames[0])
    state, _ = tr.step(state, frames[1])
    jax.block_until_ready(state.positions)
    t0 = time.perf_counter()
    for f in frames[2:]:
        state, out = tr.step(state, f)
    jax.block_until_ready(state.positions)
    return 1e3 * (time.perf_counter() - t0) / (len(frames) - 2), out


def main() -> None:
    import kltnet_jax
    from kltnet_jax import Tracker
    from kltnet_jax.bench.tracker import _frames

    frames = _frames(480, 640, 34)
    tr = Tracker.pretrained()

    def online() -> float:
        return time_online(tr, frames)[0]

    gray = cv2.cvtColor(frames[0], cv2.COLOR_RGB2GRAY) if frames.ndim == 4 else frames[0]
    p0 = cv2.goodFeaturesToTrack(gray, 150, 0.01, 30).reshape(-1, 2)

    def offline() -> float:
        tr.track(frames[:4], p0)
        t0 = time.perf_counter()
        tr.track(frames, p0)
        return 1e3 * (time.perf_counter() - t0) / (len(frames) - 1)

    online(), offline()  # compile / load, warm up
    on = [online() for _ in range(3)]
    off = [offline() for _ in range(3)]
    print(
        json.dumps(
            {"kltnet_jax": kltnet_jax.__file__, "online_ms": float(np.median(on)), "offline_ms": float(np.median(off))}
        )
    )


if __name__ == "__main__":
    main()
