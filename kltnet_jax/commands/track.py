"""`kltnet track INPUT --out DIR`: run the online tracker (redetection on) over a folder of images
or a video file and write per-frame features in a VIO-friendly shape.

Outputs in ``DIR``:

- ``features.csv``: one row per live track per frame:
  ``frame,timestamp,track_id,u,v,w_xx,w_xy,w_yy,valid`` where ``(u, v)`` are pixels (pixel
  centres at integers), ``W = [[w_xx, w_xy], [w_xy, w_yy]]`` is the normalised confidence weight
  (for residuals in normalised image coordinates) and ``timestamp`` is the video time in seconds,
  or the image file's stem when it is a number (EuRoC-style nanosecond names, written verbatim),
  else empty.
- ``features.jsonl``: one JSON object per frame with the same fields as lists.
- ``tracks.rrd`` (with ``--recording``): a rerun recording of frames, tracks and weight ellipses.
"""

from __future__ import annotations

import csv
import dataclasses
import json
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from kltnet_jax.io import read_image

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm"}


@dataclasses.dataclass(frozen=True)
class TrackArgs:
    """Track your own images."""

    input: Path
    """A folder of images (sorted by file name) or a video file."""
    out: Path = Path("kltnet_tracks")
    """Output directory."""
    max_frames: int | None = None
    """Stop after this many frames."""
    capacity: int = 150
    """Track slots (VINS-Mono's MAX_CNT)."""
    min_distance: int = 30
    """Minimum distance between features at (re)detection, pixels."""
    recording: bool = False
    """Also write ``tracks.rrd`` (rerun)."""
    refiner: str = "refiner"
    """Shipped refiner (``refiner``: R6 + LK readout, ``refiner_paper``, ``refiner_fixed``,
    ``refiner_fixed_paper``, ``refiner[_fixed]_hessian``; ``kltnet_jax.pretrained.PRETRAINED_REFINERS``)."""


def iter_frames(path: Path, max_frames: int | None = None) -> Iterator[tuple[np.ndarray, str]]:
    """Yield ``(rgb uint8 (H, W, 3), timestamp string)``; clear errors for unusable input."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"input {path} does not exist")
    n = 0
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise ValueError(f"input folder {path} holds no images ({', '.join(sorted(IMAGE_SUFFIXES))})")
        size = None
        for f in files:
            img = read_image(f)  # 8- or 16-bit, grey or colour; a one-line error naming the file
            if img.ndim == 2:
                img = np.repeat(img[..., None], 3, axis=-1)
            if size is None:
                size = img.shape[:2]
            elif img.shape[:2] != size:
                raise ValueError(
                    f"image {f} is {img.shape[1]}x{img.shape[0]}, the first was {size[1]}x{size[0]}: all "
                    f"frames must have one size"
                )
            yield img, (f.stem if f.stem.isdigit() else "")
            n += 1
            if max_frames is not None and n >= max_frames:
                return
    else:
        cap = cv2.VideoCapture(str(path))
        if not cap.isOpened():
            raise ValueError(f"cannot open video {path}")
        try:
            while max_frames is None or n < max_frames:
                ok, img = cap.read()
                if not ok:
                    break
                yield cv2.cvtColor(img, cv2.COLOR_BGR2RGB), f"{cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0:.6f}"
                n += 1
        finally:
            cap.release()
        if n == 0:
            raise ValueError(f"video {path} has no readable frames")


def run_track(cfg: TrackArgs, tracker=None) -> Path:
    """Track ``cfg.input``; returns the CSV path.  ``tracker`` overrides the shipped one (tests)."""
    from kltnet_jax.tracker import Tracker, TrackerConfig

    if tracker is None:
        tracker = Tracker.pretrained(cfg.refiner, TrackerConfig(capacity=cfg.capacity, min_distance=cfg.min_distance))
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    csv_path, jsonl_path = out / "features.csv", out / "features.jsonl"
    frames_kept, outs = [], []
    # Written to temporary names and renamed at the end, so an interrupted run leaves no file that
    # looks complete.
    tmp_csv, tmp_jsonl = csv_path.with_suffix(".csv.tmp"), jsonl_path.with_suffix(".jsonl.tmp")
    with open(tmp_csv, "w", newline="") as fc, open(tmp_jsonl, "w") as fj:
        w = csv.writer(fc)
        w.writerow(["frame", "timestamp", "track_id", "u", "v", "w_xx", "w_xy", "w_yy", "valid"])
        state = None
        for j, (rgb, ts) in enumerate(iter_frames(cfg.input, cfg.max_frames)):
            state, o = tracker.init(rgb) if state is None else tracker.step(state, rgb)
            live = np.flatnonzero(o.valid)
            for s in live:
                W = o.weights[s]
                w.writerow(
                    [
                        j,
                        ts,
                        int(o.ids[s]),
                        f"{o.positions[s, 0]:.4f}",
                        f"{o.positions[s, 1]:.4f}",
                        f"{W[0, 0]:.6g}",
                        f"{W[0, 1]:.6g}",
                        f"{W[1, 1]:.6g}",
                        1,
                    ]
                )
            fj.write(
                json.dumps(
                    {
                        "frame": j,
                        "timestamp": ts,
                        "track_id": o.ids[live].tolist(),
                        "u": o.positions[live, 0].round(4).tolist(),
                        "v": o.positions[live, 1].round(4).tolist(),
                        "w_xx": o.weights[live, 0, 0].tolist(),
                        "w_xy": o.weights[live, 0, 1].tolist(),
                        "w_yy": o.weights[live, 1, 1].tolist(),
                    }
                )
                + "\n"
            )
            if cfg.recording:
                frames_kept.append(rgb)
                outs.append(o)
    tmp_csv.replace(csv_path)
    tmp_jsonl.replace(jsonl_path)
    if cfg.recording and outs:
        from kltnet_jax._track_result import TrackResult
        from kltnet_jax.viz import write_recording

        res = TrackResult(
            tracks=np.stack([o.positions for o in outs]).astype(np.float32),
            valid=np.stack([o.valid for o in outs]),
            weights=np.stack([o.weights for o in outs]).astype(np.float32),
        )
        write_recording(out / "tracks.rrd", np.stack(frames_kept), res)
    return csv_path
