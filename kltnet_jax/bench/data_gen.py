"""`kltnet bench data_gen`: synthetic-data rendering speed (goal: >= 5 frames/s at 640x480, 2x2 AA)."""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from ._report import QUICK_TIMING, Row, time_fn

SECTION = "data_gen"


def _setup(width: int, height: int, frames: int = 8):
    # Submodules are imported directly: they resolve even where an old editable install still
    # registers data_gen as a namespace package (whose __init__ re-exports would then be absent).
    from data_gen.camera_path import intrinsics_for, random_path
    from data_gen.config import RenderConfig
    from data_gen.presets import preset
    from data_gen.scene import build_scene, enclosure

    cfg = dataclasses.replace(
        preset("train").sequence, frames=frames, render=RenderConfig(width=width, height=height, supersample=2)
    )
    rng = np.random.default_rng(0)
    extent = enclosure(cfg.scene, "room", rng)
    m = cfg.camera.wall_margin
    path = random_path(cfg.camera, frames, "smooth", np.full(3, m), extent - m, rng)
    poses = path.poses(np.arange(frames, dtype=np.float64))
    scene = build_scene(cfg.scene, extent, poses[:, :3, 3], rng)
    K = intrinsics_for(width, height, 75.0)
    return cfg, scene, K, poses


def run(quick: bool) -> list[Row]:
    width, height = (320, 240) if quick else (640, 480)
    from data_gen.config import PhotometricConfig
    from data_gen.gt import compute_tracks, sequence_flow
    from data_gen.render import Renderer
    from data_gen.sequence import render_sequence

    cfg, scene, K, poses = _setup(width, height)
    renderer = Renderer(scene, cfg.render)
    counter = iter(range(10**9))

    def render_one():
        renderer.render(K, poses[next(counter) % len(poses)])

    t_render = time_fn(render_one, **(QUICK_TIMING if quick else {"repeats": 3, "min_time": 0.5}))
    # CPU seconds per frame (all threads) do not depend on what else shares the cores; on one idle
    # core the wall-clock rate equals 1 / this.
    n_cpu = 1 if quick else 8
    c0 = time.process_time()
    for _ in range(n_cpu):
        render_one()
    cpu_render = (time.process_time() - c0) / n_cpu
    clean = dataclasses.replace(cfg, photometric=PhotometricConfig(motion_blur_prob=0.0))
    rng = np.random.default_rng(1)
    out = {}

    def render_seq():
        out["seq"] = render_sequence(scene, K, poses, clean, rng)

    t_seq = time_fn(render_seq, repeats=1, min_time=0.0)
    seq = out["seq"]  # the timed call's sequence (no third render)
    timing = QUICK_TIMING if quick else {"repeats": 3, "min_time": 0.2}
    t_tracks = time_fn(lambda: compute_tracks(seq), **timing)
    t_flow = time_fn(lambda: sequence_flow(seq, 0), **timing)
    res = f"{width}x{height}"
    return [
        Row(
            SECTION,
            f"render {res} 2x2 AA",
            1.0 / t_render,
            "frames/s",
            notes="colour + exact depth, goal >= 5 at 640x480",
        ),
        Row(
            SECTION,
            f"render {res} 2x2 AA per CPU-second",
            1.0 / cpu_render,
            "frames/CPU-s",
            notes="contention-independent; = frames/s on one idle core",
        ),
        Row(
            SECTION,
            f"sequence {res} 2x2 AA",
            len(poses) / t_seq,
            "frames/s",
            notes="render + gain/gamma/noise, no blur",
        ),
        Row(SECTION, f"GT tracks {res}", 1e3 * t_tracks, "ms/sequence", notes=f"{len(poses)} frames"),
        Row(SECTION, f"GT flow {res}", 1e3 * t_flow, "ms/pair"),
    ]
