"""Log a tracked sequence to a rerun recording (``.rrd`` file, or a spawned viewer).

Written against rerun-sdk 0.41: ``RecordingStream.set_time(timeline, sequence=...)``, one
archetype per entity.  rerun's ``Ellipses2D`` has no rotation, so the oriented W ellipses are
closed ``LineStrips2D`` polygons.  A saved file reads back with ``rerun.chunk.RrdReader`` (see
:func:`logged_entities`).

Entity layout under ``name`` (one timeline, ``frame``, with ``sequence = t``)::

    {name}/camera                  Transform3D: T_world_cam[t] (camera-to-world), when poses given
    {name}/camera/image            Pinhole from K (static), when K given: the frustum
    {name}/camera/image/rgb        Image: frames[t]
    {name}/camera/image/tracks     Points2D: valid tracks at t, one stable colour per track id
    {name}/camera/image/trails     LineStrips2D: each valid track's last ``trail`` frames
    {name}/camera/image/weights    LineStrips2D: one closed polygon per valid track (W ellipse)
    {name}/camera/image/gt         Points2D: visible ground truth, when given
    {name}/camera/image/errors     LineStrips2D: prediction -> ground truth segments
    {name}/error/median_px         Scalars: median pixel error of the valid, visible tracks
    {name}/trajectory              LineStrips3D: camera centres of all frames (static)
    {name}/points                  Points3D: ``points_world`` (static), coloured like the tracks

The 2-D entities live under the pinhole's entity, so a viewer draws them both over the image and
inside the 3-D frustum.  Pixel coordinates are DESIGN.md's: ``(x, y)`` with pixel centres at
integers; rerun's viewer puts the top-left pixel's centre at ``(0.5, 0.5)`` (rerun issue #3896),
so every 2-D position, and the principal point of the logged pinhole, is shifted by half a pixel
when logged: points then sit on the pixels they name, and 3-D points project onto them.
"""

from __future__ import annotations

import colorsys
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr

from .._track_result import TrackResult

TIMELINE = "frame"

# Golden-ratio hue steps keep neighbouring ids far apart in hue for any number of tracks.
_GOLDEN = 0.6180339887498949
_ELLIPSE_VERTICES = 32
# rerun's image space has the top-left pixel's centre at (0.5, 0.5); ours has it at (0, 0).
_RERUN_PIXEL_OFFSET = 0.5
# Sizes in UI points, not pixels, so markers stay legible at any image size and zoom.
_POINT_RADIUS = float(rr.Radius.ui_points(2.5))
_GT_RADIUS = float(rr.Radius.ui_points(1.5))
_LINE_RADIUS = float(rr.Radius.ui_points(0.75))


def track_colors(ids: np.ndarray) -> np.ndarray:
    """``(N, 3)`` uint8 RGB colours, a function of the track id alone (stable across frames/runs)."""
    ids = np.asarray(ids, np.int64).reshape(-1)
    out = np.empty((ids.size, 3), np.uint8)
    for k, i in enumerate(ids):
        hue = (int(i) * _GOLDEN) % 1.0
        out[k] = np.round(255 * np.array(colorsys.hsv_to_rgb(hue, 0.85, 0.95)))
    return out


def weight_ellipses(
    centers: np.ndarray,
    W: np.ndarray,
    *,
    K: np.ndarray | None = None,
    scale_px: float = 4.0,
    max_radius_px: float = 40.0,
    vertices: int = _ELLIPSE_VERTICES,
) -> np.ndarray:
    """Closed polygons ``(N, vertices + 1, 2)`` in pixels outlining each feature's weight ``W``.

    Scaling.  ``W`` weighs residuals in normalised image coordinates (TrackResult), so the ellipse
    drawn is ``{r : r^T W r = 1}``: semi-axes along ``W``'s eigenvectors with lengths
    ``1 / sqrt(eigenvalue)``, the 1-sigma ellipse if ``W`` is an inverse covariance.  Normalised
    units are mapped to pixels by ``K[:2, :2]`` divided by its mean focal length and multiplied by
    ``scale_px``: an identity ``W`` draws a circle of radius ``scale_px`` pixels, ``W = s I`` a circle
    of radius ``scale_px / sqrt(s)`` (higher confidence, smaller ellipse), and a non-square pixel
    aspect (``fx != fy``) distorts the ellipse as it distorts the residuals.  No point of an
    outline lies further than ``max_radius_px`` from its feature (semi-axes clipped, then the
    outline clipped radially), so near-zero weights (rejected features) stay on screen; exactly
    zero or non-finite weights draw a circle of that radius.
    """
    centers = np.asarray(centers, np.float64).reshape(-1, 2)
    W = np.asarray(W, np.float64).reshape(-1, 2, 2)
    W = 0.5 * (W + np.swapaxes(W, -1, -2))
    W = np.where(np.isfinite(W), W, 0.0)
    lam, V = np.linalg.eigh(W)
    tiny = (scale_px / max_radius_px) ** 2
    semi = scale_px / np.sqrt(np.maximum(lam, tiny))  # (N, 2), already clipped to max_radius_px
    A = np.eye(2)
    if K is not None:
        A = np.asarray(K, np.float64)[:2, :2]
        A = A / (0.5 * (A[0, 0] + A[1, 1]))  # keep the pixel aspect, not the focal length
    theta = np.linspace(0.0, 2.0 * np.pi, vertices + 1)
    circle = np.stack([np.cos(theta), np.sin(theta)], axis=0)  # (2, V+1); last vertex closes it
    offsets = np.einsum("ij,njk,nk,kv->niv", A, V, semi, circle)
    # the pixel-space map A can stretch a clipped axis past the limit: clip lengths once more
    length = np.linalg.norm(offsets, axis=1, keepdims=True)
    offsets = offsets * np.minimum(1.0, max_radius_px / np.maximum(length, 1e-12))
    return (centers[:, :, None] + offsets).transpose(0, 2, 1).astype(np.float32)


def _recent_trail(tracks: np.ndarray, valid: np.ndarray, t: int, p: int, trail: int) -> np.ndarray:
    """Positions of track ``p`` over the unbroken valid run ending at ``t``, at most ``trail`` back."""
    start = t
    while start - 1 >= max(0, t - trail) and valid[start - 1, p]:
        start -= 1
    return tracks[start : t + 1, p]


def _check_inputs(frames, tracks, gt, gt_visible, K, T_world_cam, points_world) -> None:
    T, P = tracks.valid.shape
    if frames.ndim not in (3, 4) or frames.shape[0] != T:
        raise ValueError(f"log_sequence: frames must be (T, H, W[, 3]) with T = {T} (tracks), got {frames.shape}")
    if (gt is None) != (gt_visible is None):
        raise ValueError("log_sequence: pass gt and gt_visible together")
    if gt is not None and (np.shape(gt) != (T, P, 2) or np.shape(gt_visible) != (T, P)):
        raise ValueError(
            f"log_sequence: gt must be ({T}, {P}, 2) and gt_visible ({T}, {P}), got "
            f"{np.shape(gt)} and {np.shape(gt_visible)}"
        )
    if K is not None and np.shape(K) != (3, 3):
        raise ValueError(f"log_sequence: K must be (3, 3), got {np.shape(K)}")
    if T_world_cam is not None and np.shape(T_world_cam) != (T, 4, 4):
        raise ValueError(f"log_sequence: T_world_cam must be ({T}, 4, 4), got {np.shape(T_world_cam)}")
    if points_world is not None and (np.ndim(points_world) != 2 or np.shape(points_world)[1] != 3):
        raise ValueError(f"log_sequence: points_world must be (N, 3), got {np.shape(points_world)}")


def _log_pinhole(rec: rr.RecordingStream, path: str, K: np.ndarray, hw: tuple[int, int]) -> None:
    """The camera's pinhole (static), its principal point shifted to rerun's pixel centres."""
    K_rr = np.asarray(K, np.float64).copy()
    K_rr[:2, 2] += _RERUN_PIXEL_OFFSET
    rec.log(path, rr.Pinhole(image_from_camera=K_rr, resolution=[hw[1], hw[0]]), static=True)


def log_sequence(
    rec: rr.RecordingStream,
    frames: np.ndarray,
    tracks: TrackResult,
    *,
    gt: np.ndarray | None = None,
    gt_visible: np.ndarray | None = None,
    K: np.ndarray | None = None,
    T_world_cam: np.ndarray | None = None,
    points_world: np.ndarray | None = None,
    name: str = "kltnet",
    trail: int = 10,
    ellipse_scale_px: float = 4.0,
    ellipse_max_px: float = 40.0,
    jpeg_quality: int | None = None,
) -> None:
    """Log ``frames (T, H, W[, 3]) uint8`` and ``tracks`` to ``rec`` (entity layout: module docstring).

    ``gt (T, P, 2)`` / ``gt_visible (T, P)``: ground-truth tracks (pixels) for the GT points and
    the error segments.  ``K`` (pixels) gives the pinhole frustum and the pixel aspect of the W
    ellipses (:func:`weight_ellipses` documents their scaling, ``ellipse_scale_px`` and
    ``ellipse_max_px``).  ``T_world_cam (T, 4, 4)`` (camera-to-world) places the camera and draws the
    trajectory.  ``points_world (N, 3)``: 3-D points in the world frame, ground truth or
    triangulated; rows ``i < P`` take track ``i``'s colour, non-finite rows are skipped.  ``trail``:
    how many past frames each track's polyline spans.  ``jpeg_quality`` compresses RGB frames
    (smaller files); ``None`` stores them raw.  Lost tracks (``valid`` False) are not drawn.
    """
    frames = np.asarray(frames)
    _check_inputs(frames, tracks, gt, gt_visible, K, T_world_cam, points_world)
    pos = np.asarray(tracks.tracks, np.float64)
    valid = np.asarray(tracks.valid, bool) & np.all(np.isfinite(pos), axis=-1)
    weights = np.asarray(tracks.weights, np.float64)
    T, P = valid.shape
    ids = np.arange(P)
    colors = track_colors(ids)
    off = _RERUN_PIXEL_OFFSET
    image_path = f"{name}/camera/image"

    if K is not None:
        _log_pinhole(rec, image_path, K, frames.shape[1:3])
    if T_world_cam is not None:
        centres = np.asarray(T_world_cam, np.float64)[:, :3, 3]
        rec.log(f"{name}/trajectory", rr.LineStrips3D([centres]), static=True)
    if points_world is not None:
        pts = np.asarray(points_world, np.float64)
        keep = np.all(np.isfinite(pts), axis=1)
        pcol = np.full((len(pts), 3), 200, np.uint8)
        pcol[: min(P, len(pts))] = colors[: min(P, len(pts))]
        rec.log(f"{name}/points", rr.Points3D(pts[keep], colors=pcol[keep]), static=True)
    if gt is not None:
        gt = np.asarray(gt, np.float64)
        gt_ok = np.asarray(gt_visible, bool) & np.all(np.isfinite(gt), axis=-1)

    for t in range(T):
        rec.set_time(TIMELINE, sequence=t)
        if T_world_cam is not None:
            Tw = np.asarray(T_world_cam[t], np.float64)
            rec.log(f"{name}/camera", rr.Transform3D(translation=Tw[:3, 3], mat3x3=Tw[:3, :3]))
        image = rr.Image(frames[t])
        if jpeg_quality is not None and frames.ndim == 4:
            image = image.compress(jpeg_quality=jpeg_quality)
        rec.log(f"{image_path}/rgb", image)

        live = np.flatnonzero(valid[t])
        # Every 2-D entity is logged every frame, empty or not, so nothing from t-1 lingers.
        rec.log(
            f"{image_path}/tracks",
            rr.Points2D(
                pos[t, live] + off,
                colors=colors[live],
                labels=[str(i) for i in live],
                show_labels=False,
                radii=_POINT_RADIUS,
            ),
        )
        strips = [_recent_trail(pos, valid, t, p, trail) + off for p in live.tolist()]
        keep = [k for k, s in enumerate(strips) if len(s) >= 2]
        rec.log(
            f"{image_path}/trails",
            rr.LineStrips2D([strips[k] for k in keep], colors=colors[live[keep]], radii=_LINE_RADIUS),
        )
        polys = weight_ellipses(
            pos[t, live],
            weights[t, live],
            K=K,
            scale_px=ellipse_scale_px,
            max_radius_px=ellipse_max_px,
        )
        rec.log(
            f"{image_path}/weights",
            rr.LineStrips2D(list(polys + off), colors=colors[live], radii=_LINE_RADIUS),
        )
        if gt is not None:
            seen = np.flatnonzero(gt_ok[t])
            rec.log(
                f"{image_path}/gt",
                rr.Points2D(gt[t, seen] + off, colors=[255, 255, 255], radii=_GT_RADIUS),
            )
            both = np.flatnonzero(gt_ok[t] & valid[t])
            segs = np.stack([pos[t, both], gt[t, both]], axis=1) + off
            rec.log(f"{image_path}/errors", rr.LineStrips2D(list(segs), colors=[255, 40, 40], radii=_LINE_RADIUS))
            if both.size:
                err = np.linalg.norm(pos[t, both] - gt[t, both], axis=-1)
                rec.log(f"{name}/error/median_px", rr.Scalars(float(np.median(err))))


def new_recording(
    path: str | Path | None = None, *, application_id: str = "kltnet", spawn: bool = False
) -> rr.RecordingStream:
    """A fresh recording (its own id, so several in one process stay apart) streaming to ``path``
    (``.rrd``) and/or to a spawned viewer.  ``spawn`` needs a rerun viewer on this machine."""
    rec = rr.RecordingStream(application_id, recording_id=uuid.uuid4())
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        rec.save(path)
    if spawn:
        rec.spawn()
    return rec


def write_recording(
    path: str | Path,
    frames: np.ndarray,
    tracks: TrackResult,
    *,
    application_id: str = "kltnet",
    spawn: bool = False,
    **log_kwargs: Any,
) -> Path:
    """Log a sequence (:func:`log_sequence` arguments) into a new ``.rrd`` at ``path``; return it.

    The file is complete (flushed and closed, footer written) when this returns.
    """
    path = Path(path)
    rec = new_recording(path, application_id=application_id, spawn=spawn)
    try:
        log_sequence(rec, frames, tracks, **log_kwargs)
        rec.flush()
    finally:
        rec.disconnect()
    return path


def logged_entities(path: str | Path) -> dict[str, set[str]]:
    """``{entity path: component column names}`` of the first recording in an ``.rrd`` file.

    Reads with rerun's own reader (``rerun.chunk.RrdReader``), so it checks what a viewer would
    load.  Entity paths carry rerun's leading ``/``; rerun's internal ``/__properties`` is left out.
    """
    from rerun.chunk import RrdReader

    out: dict[str, set[str]] = {}
    for chunk in RrdReader(str(path)).stream().to_chunks():
        if chunk.entity_path.startswith("/__"):
            continue
        names = set(chunk.to_record_batch().schema.names)
        names -= {"rerun.controls.RowId", *chunk.timeline_names}
        out.setdefault(chunk.entity_path, set()).update(names)
    return out


def log_vio_frame(
    rec: rr.RecordingStream,
    t: int,
    frame: np.ndarray,
    ids: np.ndarray,
    positions: np.ndarray,
    *,
    K: np.ndarray | None = None,
    name: str = "vio",
    jpeg_quality: int | None = 75,
) -> None:
    """One frame of a VIO run as the front end saw it: ``{name}/camera/image/rgb`` and the
    observations fed to the back end, ``positions (N, 2)`` pixels with their track ``ids (N,)``
    (``{name}/camera/image/observations``, one stable colour per id).  ``K`` logs the pinhole
    (statically, once is enough)."""
    off = _RERUN_PIXEL_OFFSET
    image_path = f"{name}/camera/image"
    if K is not None:
        _log_pinhole(rec, image_path, K, frame.shape[:2])
    rec.set_time(TIMELINE, sequence=t)
    image = rr.Image(frame)
    if jpeg_quality is not None:
        image = image.compress(jpeg_quality=jpeg_quality)
    rec.log(f"{image_path}/rgb", image)
    ids = np.asarray(ids)
    rec.log(
        f"{image_path}/observations",
        rr.Points2D(np.asarray(positions, np.float64) + off, colors=track_colors(ids), radii=_POINT_RADIUS),
    )


def log_vio_trajectories(
    rec: rr.RecordingStream,
    groundtruth: np.ndarray,
    estimates: dict[str, np.ndarray],
    *,
    frame_poses: np.ndarray | None = None,
    name: str = "vio",
) -> None:
    """Trajectories of a VIO run in the world frame, static: ``{name}/groundtruth`` and one
    ``{name}/estimate/<label>`` per entry of ``estimates`` (``(N, 4, 4)`` body-to-world poses, already
    aligned to the ground truth).  ``frame_poses (T, 4, 4)`` (camera-to-world, one per logged frame)
    moves ``{name}/camera`` along the frame timeline, so the image sits in its estimated frustum."""

    def centres(T):
        return np.asarray(T, np.float64)[:, :3, 3]

    rec.log(f"{name}/groundtruth", rr.LineStrips3D([centres(groundtruth)], colors=[255, 255, 255]), static=True)
    for k, (label, T) in enumerate(estimates.items()):
        color = (255 * np.asarray(colorsys.hsv_to_rgb((0.08 + 0.3 * k) % 1.0, 0.9, 1.0))).astype(np.uint8)
        rec.log(f"{name}/estimate/{label}", rr.LineStrips3D([centres(T)], colors=[color]), static=True)
    if frame_poses is not None:
        for t, Tw in enumerate(np.asarray(frame_poses, np.float64)):
            rec.set_time(TIMELINE, sequence=t)
            rec.log(f"{name}/camera", rr.Transform3D(translation=Tw[:3, 3], mat3x3=Tw[:3, :3]))
