"""Back-end speed on a synthetic sequence (a script, not a test: timings are not asserted).

    python tests/vio/speed_vio.py [--seconds 12] [--landmarks 750] [--smoother batch incremental]

~150 tracks per frame at 20 Hz (750 landmarks on the wall of ``_scene``), 200 Hz IMU with EuRoC
noise and constant biases, 1 px pixel noise and 2% gross outliers (3-50 px).  Prints frames per
second of ``run_vio`` (after one warm-up run that compiles the triangulation), the 95th
percentile of the per-frame time, the share spent in the JAX triangulation, and the ATE.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", ".."))

import numpy as np  # noqa: E402

from kltnet_jax.vio import (  # noqa: E402
    ImuData,
    VioConfig,
    _backend,  # noqa: E402
    ate,
    run_vio,
)
from tests.vio._scene import make_scene  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=12.0)
    ap.add_argument("--landmarks", type=int, default=750)
    ap.add_argument("--smoother", nargs="+", default=["batch", "incremental"])
    args = ap.parse_args(argv)

    sc = make_scene(duration_s=args.seconds, n_landmarks=args.landmarks, imu_hz=200.0, seed=2)
    rng = np.random.default_rng(1)
    uv = sc.uv + rng.normal(0.0, 1.0, sc.uv.shape)
    gross = rng.random(sc.visible.shape) < 0.02
    uv = uv + gross[..., None] * rng.uniform(3, 50, uv.shape) * rng.choice([-1, 1], uv.shape)
    obs = sc.observations(uv=uv, sigma_px=1.0)
    n, dt = sc.noise, float(np.mean(np.diff(sc.imu.t_s)))
    imu = ImuData(
        sc.imu.t_s,
        sc.imu.gyro + rng.normal(0, n.gyro_noise_density / np.sqrt(dt), sc.imu.gyro.shape) + 0.002,
        sc.imu.accel + rng.normal(0, n.accel_noise_density / np.sqrt(dt), sc.imu.accel.shape) + 0.05,
    )
    print(f"{len(obs)} frames at 20 Hz, {sc.visible.sum(1).mean():.0f} tracks/frame (min {sc.visible.sum(1).min()})")
    run_vio(obs[:80], imu, sc.calib, sc.noise, sc.init, VioConfig())  # compile the triangulation

    spent = {"tri": 0.0}
    real_tri = _backend.triangulate_tracks

    def timed_tri(*a, **k):
        t0 = time.perf_counter()
        out = real_tri(*a, **k)
        spent["tri"] += time.perf_counter() - t0
        return out

    _backend.triangulate_tracks = timed_tri
    for smoother in args.smoother:
        spent["tri"] = 0.0
        t0 = time.perf_counter()
        res = run_vio(obs, imu, sc.calib, sc.noise, sc.init, VioConfig(smoother=smoother))
        wall = time.perf_counter() - t0
        a = ate(res.t_s, res.T_world_imu, sc.frame_t, sc.T_world_imu).rmse_m
        print(
            f"{smoother:12s} {len(obs) / wall:6.1f} frames/s ({len(obs) / wall / 20:.1f}x real time), "
            f"p95 frame {np.percentile(res.frame_time_s, 95) * 1e3:.0f} ms, keyframe mean "
            f"{res.frame_time_s[res.frame_is_keyframe].mean() * 1e3:.0f} ms, triangulation "
            f"{spent['tri'] / wall * 100:.0f}% ({spent['tri'] / len(res.t_s) * 1e3:.1f} ms/keyframe), "
            f"ATE {a * 1e3:.1f} mm, {len(res.t_s)} keyframes, {len(res.failures)} GTSAM failures"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
