"""Smooth random camera trajectories, continuous in time so motion blur can sample sub-frame poses.

World frame: z up.  Camera frame (DESIGN.md): x right, y down, z forward.  A path is a function of
continuous frame time ``tau`` in ``[0, T - 1]`` returning ``T_world_cam`` (camera-to-world).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from kltnet_jax.geometry import make_pose, rotation_from_axis_angle

from .config import CameraConfig

_UP = np.array([0.0, 0.0, 1.0])


def catmull_rom(ctrl: np.ndarray, samples_per_segment: int) -> np.ndarray:
    """Dense uniform Catmull-Rom curve through ``ctrl (N, D)`` (end points repeated): ``(M, D)``."""
    p = np.concatenate([ctrl[:1], ctrl, ctrl[-1:]], axis=0)
    s = np.linspace(0.0, 1.0, samples_per_segment, endpoint=False)[:, None]
    out = []
    for i in range(1, len(p) - 2):
        p0, p1, p2, p3 = p[i - 1], p[i], p[i + 1], p[i + 2]
        out.append(
            0.5
            * ((2 * p1) + (-p0 + p2) * s + (2 * p0 - 5 * p1 + 4 * p2 - p3) * s**2 + (-p0 + 3 * p1 - 3 * p2 + p3) * s**3)
        )
    out.append(ctrl[-1:])
    return np.concatenate(out, axis=0)


def look_at_rotation(forward: np.ndarray) -> np.ndarray:
    """``R_world_cam`` whose z axis is ``forward (..., 3)`` with image 'down' towards world -z."""
    z = forward / np.linalg.norm(forward, axis=-1, keepdims=True)
    x = np.cross(z, _UP)
    x /= np.linalg.norm(x, axis=-1, keepdims=True)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=-1)


@dataclasses.dataclass(frozen=True)
class CameraPath:
    """A trajectory sampled densely; :meth:`poses` interpolates it at any frame time."""

    arc_positions: np.ndarray
    """``(M, 3)`` dense positions along the path."""
    arc_length: np.ndarray
    """``(M,)`` cumulative arc length of ``arc_positions``."""
    speed: np.ndarray
    """``(T,)`` metres travelled per frame (smoothly varying)."""
    dir_knots: np.ndarray
    """``(K, 3)`` viewing directions at evenly spaced frame times."""
    noise: np.ndarray
    """``(3, 3)`` (amplitude rad, frequency rad/frame, phase) of yaw/pitch/roll jitter."""
    burst: tuple[float, float, float]
    """(start frame, length in frames, peak yaw rate rad/frame); length 0 = no burst."""
    frames: int
    """Number of frames ``T``."""

    def positions(self, tau: np.ndarray) -> np.ndarray:
        travelled = np.concatenate([[0.0], np.cumsum(self.speed[:-1])])
        s = np.interp(tau, np.arange(self.frames), travelled)
        return np.stack([np.interp(s, self.arc_length, self.arc_positions[:, k]) for k in range(3)], -1)

    def _directions(self, tau: np.ndarray) -> np.ndarray:
        dense = catmull_rom(self.dir_knots, 64)
        grid = np.linspace(0.0, self.frames - 1, len(dense))
        return np.stack([np.interp(tau, grid, dense[:, c]) for c in range(3)], -1)

    def _burst_yaw(self, tau: np.ndarray) -> np.ndarray:
        t0, length, rate = self.burst
        if length <= 0:
            return np.zeros_like(tau)
        x = np.clip(tau - t0, 0.0, length)
        # Integral of rate * sin^2(pi x / length): a smooth rise and fall of the yaw rate.
        return rate * (x / 2 - length / (4 * np.pi) * np.sin(2 * np.pi * x / length))

    def poses(self, tau: np.ndarray) -> np.ndarray:
        """``T_world_cam (N, 4, 4)`` float64 at frame times ``tau (N,)``."""
        tau = np.asarray(tau, np.float64)
        d = self._directions(tau)
        R_burst = rotation_from_axis_angle(_UP[None] * self._burst_yaw(tau)[:, None])
        d = np.einsum("nij,nj->ni", R_burst, d)
        R = look_at_rotation(d)
        amp, freq, phase = self.noise
        ang = amp[None] * np.sin(freq[None] * tau[:, None] + phase[None])
        # Jitter about the camera's own axes (pitch about x, yaw about y, roll about z).
        R = R @ rotation_from_axis_angle(ang)
        return make_pose(R, self.positions(tau))


def limit_speed(dense: np.ndarray, arc: np.ndarray, per_frame: np.ndarray, max_accel: float) -> np.ndarray:
    """Per-frame travel ``(T,)`` no faster than ``per_frame`` whose accelerations stay below ``max_accel``.

    ``dense (M, 3)`` is the path with cumulative arc length ``arc (M,)``.  The speed limit along the
    arc is ``min(nominal, sqrt(max_accel / curvature))`` (centripetal bound), then a backward and a
    forward pass bound the change of ``v^2`` between samples by ``2 max_accel ds`` (along-path
    bound); integrating ``ds / v`` gives the arc length reached at every frame.  Units are metres
    and frames.  No randomness is drawn.
    """
    seg = np.diff(dense, axis=0)
    length = np.linalg.norm(seg, axis=1)
    unit = seg / np.maximum(length, 1e-12)[:, None]
    turn = np.arccos(np.clip(np.einsum("ij,ij->i", unit[:-1], unit[1:]), -1.0, 1.0))
    curvature = np.zeros(len(dense))
    curvature[1:-1] = turn / np.maximum(0.5 * (length[:-1] + length[1:]), 1e-12)
    frames = len(per_frame)
    travelled = np.concatenate([[0.0], np.cumsum(per_frame[:-1])])
    v = np.minimum(np.interp(arc, travelled, per_frame), np.sqrt(max_accel / np.maximum(curvature, 1e-12)))
    ds = np.diff(arc)
    for i in range(len(v) - 2, -1, -1):
        v[i] = min(v[i], np.sqrt(v[i + 1] ** 2 + 2 * max_accel * ds[i]))
    for i in range(len(v) - 1):
        v[i + 1] = min(v[i + 1], np.sqrt(v[i] ** 2 + 2 * max_accel * ds[i]))
    # Time (frames) to reach each arc sample at the trapezoid-average speed; the camera stops at the
    # end of the arc if it would get there early.
    t = np.concatenate([[0.0], np.cumsum(ds / np.maximum(0.5 * (v[:-1] + v[1:]), 1e-9))])
    s = np.interp(np.arange(frames, dtype=np.float64), t, arc)
    return np.append(np.diff(s), s[-1] - s[-2] if frames > 1 else 0.0)


def limit_yaw_steps(dirs: np.ndarray, max_turn: float) -> np.ndarray:
    """Viewing directions ``(K, 3)`` whose yaw changes by at most ``max_turn`` (radians) per knot.

    Each knot's yaw is pulled towards the (already limited) previous knot's; horizontal length and
    height of every direction are kept.
    """
    out = dirs.copy()
    for k in range(1, len(out)):
        prev = np.arctan2(out[k - 1, 1], out[k - 1, 0])
        yaw = np.arctan2(out[k, 1], out[k, 0])
        step = (yaw - prev + np.pi) % (2 * np.pi) - np.pi
        if abs(step) > max_turn:
            yaw = prev + np.sign(step) * max_turn
            horiz = np.linalg.norm(out[k, :2])
            out[k, :2] = horiz * np.array([np.cos(yaw), np.sin(yaw)])
    return out


def random_path(
    cfg: CameraConfig, frames: int, motion: str, lo: np.ndarray, hi: np.ndarray, rng: np.random.Generator
) -> CameraPath:
    """A random path kept inside the axis-aligned box ``[lo, hi]`` (walls already shrunk by the margin)."""
    slow = motion == "slow"
    speed = rng.uniform(*(cfg.slow_speed if slow else cfg.speed))
    wobble = 1.0 + 0.25 * np.sin(rng.uniform(0.05, 0.3) * np.arange(frames) + rng.uniform(0, 2 * np.pi))
    per_frame = speed * wobble
    need = float(per_frame.sum()) + cfg.control_spacing
    step = min(cfg.control_spacing, max(need / 3, 1e-3))
    # A random walk of control points with a slowly turning heading, reflected at the box.
    ctrl = [rng.uniform(lo, hi)]
    heading = rng.normal(size=3) * np.array([1.0, 1.0, 0.2])
    heading /= np.linalg.norm(heading)
    length = 0.0
    while length < need or len(ctrl) < 4:
        heading = heading + rng.normal(size=3) * np.array([0.5, 0.5, 0.1])
        heading /= np.linalg.norm(heading)
        nxt = ctrl[-1] + step * heading
        for k in range(3):
            if nxt[k] < lo[k] or nxt[k] > hi[k]:
                heading[k] = -heading[k]
                nxt[k] = np.clip(2 * np.clip(nxt[k], lo[k], hi[k]) - nxt[k], lo[k], hi[k])
        length += float(np.linalg.norm(nxt - ctrl[-1]))
        ctrl.append(nxt)
    dense = np.clip(catmull_rom(np.asarray(ctrl), 50), lo, hi)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
    if cfg.max_accel is not None:
        per_frame = limit_speed(dense, arc, per_frame, cfg.max_accel)

    n_knots = 3 if slow else max(3, frames // cfg.look_interval + 2)
    travelled = np.concatenate([[0.0], np.cumsum(per_frame[:-1])])
    knot_s = np.interp(np.linspace(0, frames - 1, n_knots), np.arange(frames), travelled)
    knot_pos = np.stack([np.interp(knot_s, arc, dense[:, k]) for k in range(3)], -1)
    # Look across the enclosure: of a few random targets take the farthest, so views are rarely
    # filled by the nearest wall; slow paths keep one target (little rotation).
    dirs = []
    for k in range(n_knots):
        if k == 0 or not slow:
            cand = rng.uniform(lo, hi, size=(6, 3))
            target = cand[np.argmax(np.linalg.norm(cand - knot_pos[k], axis=1))]
        d = target - knot_pos[k]
        horiz = max(float(np.linalg.norm(d[:2])), 1e-6)
        d[2] = np.clip(d[2], -0.45 * horiz, 0.45 * horiz)  # pitch within about +-24 degrees
        dirs.append(d / np.linalg.norm(d))
    dirs = np.asarray(dirs)
    if cfg.max_view_turn_deg is not None:
        dirs = limit_yaw_steps(dirs, np.deg2rad(cfg.max_view_turn_deg))

    amp = np.deg2rad(cfg.rotation_noise) * (0.3 if slow else 1.0) * rng.uniform(0.3, 1.0, 3)
    amp[2] *= 0.5  # roll stays smaller than pitch/yaw, as for a hand-held or robot camera
    noise = np.stack([amp, rng.uniform(0.05, 0.4, 3), rng.uniform(0, 2 * np.pi, 3)])

    burst = (0.0, 0.0, 0.0)
    if motion == "rotation_burst":
        length_f = float(min(rng.integers(cfg.burst_frames[0], cfg.burst_frames[1] + 1), max(frames - 1, 1)))
        start = float(rng.uniform(0.0, max(frames - 1 - length_f, 0.0)))
        rate = np.deg2rad(rng.uniform(*cfg.burst_rate)) * rng.choice([-1.0, 1.0])
        burst = (start, length_f, float(rate))
    return CameraPath(dense, arc, per_frame, dirs, noise, burst, frames)


def intrinsics_for(width: int, height: int, hfov_deg: float) -> np.ndarray:
    """Square-pixel pinhole with the principal point at the image centre ((W-1)/2, (H-1)/2)."""
    f = 0.5 * width / np.tan(0.5 * np.deg2rad(hfov_deg))
    return np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])
