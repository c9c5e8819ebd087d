"""Precision probes of a refiner and of a whole tracker: questions whose answer is known exactly.

Every function returns a flat dict of plain floats (keys documented in its docstring); nothing
here writes files or prints (``kltnet_jax.eval.probe_report`` gathers them into one report,
which ``kltnet probe-refiner`` writes).

- :func:`identical_triplets`: X0 = X_{j-1} = X_j, zero motion priors: the true offset is exactly 0.
- :func:`shift_response`: X0 = X_{j-1} = patch(I, p), X_j = patch(I, p + s e_axis): the true offset
  is -s e_axis; gain = -(median offset along the axis) / s.
- :func:`one_step_from_gt`: one refinement started from the ground-truth previous position, as a
  tracker that has been exact so far; compared with the coarse position and with one step of
  OpenCV's pyramidal LK from the same position.
- :func:`shifted_image`: two frames area-downsampled from one photograph, the second cropped
  ``factor * s`` high-resolution pixels further, so the true motion is exactly ``-s`` px; the full
  tracker (coarse flow + refiner) against OpenCV KLT.

Coordinates: ``(x, y)`` pixels, pixel centres at integers (DESIGN.md).  Patches are float32 in
[0, 1], cut by :func:`kltnet_jax.ops.extract_patches`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import cv2
import jax.numpy as jnp
import numpy as np

from kltnet_jax.models import RefinerOutput, sparse_flow
from kltnet_jax.ops import extract_patches

RefineFn = Callable[..., RefinerOutput]
"""``refine(x0, x_prev, x_cur, f_coarse, f_prev)`` on a batch ``(B, r, r)`` / ``(B, 2)``."""

TrackFn = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""``track(frames (2, H, W) uint8, points (P, 2)) -> (P, 2)`` positions in the second frame."""

KLT_PARAMS = dict(winSize=(21, 21), maxLevel=3, criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01))
"""OpenCV LK with VINS-Mono's settings, as :func:`kltnet_jax.eval.baselines.klt_track`."""


def _median_norm(v: np.ndarray) -> float:
    return float(np.median(np.linalg.norm(v, axis=-1))) if len(v) else float("nan")


def identical_triplets(refine: RefineFn, patches: np.ndarray) -> dict[str, float]:
    """The refiner's offset when all three patches are ``patches (B, r, r)`` and both flow priors
    are zero (true offset 0).

    Keys: ``median`` (median offset magnitude, px), ``p90``, ``mean_x``/``mean_y`` (bias, px),
    ``std_x``/``std_y`` (per-axis scatter, px), ``n``.
    """
    x = jnp.asarray(patches, jnp.float32)
    z = jnp.zeros((len(x), 2), jnp.float32)
    off = np.asarray(refine(x, x, x, z, z).offset)
    mag = np.linalg.norm(off, axis=-1)
    return {
        "median": float(np.median(mag)),
        "p90": float(np.percentile(mag, 90)),
        "mean_x": float(off[:, 0].mean()),
        "mean_y": float(off[:, 1].mean()),
        "std_x": float(off[:, 0].std()),
        "std_y": float(off[:, 1].std()),
        "n": float(len(off)),
    }


def shift_response(
    refine: RefineFn,
    image: np.ndarray,
    points: np.ndarray,
    shifts: Sequence[float],
    patch_size: int = 31,
) -> dict[str, float]:
    """Offsets for X_j cut ``s`` px away along x, then y, from where X0 = X_{j-1} were cut.

    ``image (H, W)`` float32 in [0, 1]; ``points (B, 2)``.  ``f_coarse`` is the injected shift
    (what a coarse flow that moved the point by ``s`` reports), ``f_prev`` zero.  For each axis
    ``a`` and shift ``s`` the keys ``{a}@{s}/gain`` (= -median offset along a / s),
    ``{a}@{s}/residual`` (median |offset + s e_a|, px) and ``{a}@{s}/cross`` (median offset across
    a, px).  Shift 0 is skipped (:func:`identical_triplets` covers it).
    """
    img = jnp.asarray(image, jnp.float32)
    p = jnp.asarray(points, jnp.float32)
    x_ref, _ = extract_patches(img, p, patch_size)
    out: dict[str, float] = {}
    for axis, name in ((0, "x"), (1, "y")):
        for s in shifts:
            if s == 0:
                continue
            d = np.zeros(2, np.float32)
            d[axis] = s
            fc = jnp.broadcast_to(jnp.asarray(d), p.shape)
            x_cur, _ = extract_patches(img, p + fc, patch_size)
            off = np.asarray(refine(x_ref, x_ref, x_cur, fc, jnp.zeros_like(fc)).offset)
            out[f"{name}@{s:g}/gain"] = float(-np.median(off[:, axis]) / s)
            out[f"{name}@{s:g}/residual"] = _median_norm(off + d)
            out[f"{name}@{s:g}/cross"] = float(np.median(np.abs(off[:, 1 - axis])))
    return out


def one_step_from_gt(
    refine: RefineFn,
    grays: np.ndarray,
    frames_u8: np.ndarray,
    flows_quarter: np.ndarray,
    gt: np.ndarray,
    visible: np.ndarray,
    *,
    flow_scale: int = 4,
    patch_size: int = 31,
) -> dict[str, float]:
    """One refinement from the GT position of frame j-1 into frame j, for every j >= 1.

    ``grays (T, H, W)`` float32 [0, 1] and ``frames_u8 (T, H, W)`` uint8 grayscale of one sequence,
    ``flows_quarter (T-1, h4, w4, 2)`` its coarse flows (1/``flow_scale``-resolution pixels),
    ``gt (T, P, 2)``, ``visible (T, P)``.  Scored where the track is visible in frames 0, j-1 and j
    and both patches lie inside their images.  X0 is cut at GT in frame 0, X_{j-1} at GT in j-1;
    ``f_prev = gt_{j-1} - gt_{j-2}``.

    Keys: ``coarse`` / ``refined`` / ``klt`` (median error, px, of the coarse position, the refined
    one and OpenCV LK one step from GT), ``refined_p90``, ``klt_p90``, ``n`` (NaN errors and
    ``n = 0`` when nothing could be scored).
    """
    g = jnp.asarray(grays, jnp.float32)
    x0_all, _ = extract_patches(g[0], jnp.asarray(gt[0], jnp.float32), patch_size)
    e_coarse, e_ref, e_klt = [], [], []
    for j in range(1, len(grays)):
        keep = visible[0] & visible[j - 1] & visible[j]
        if not keep.any():
            continue
        p_prev = jnp.asarray(gt[j - 1][keep], jnp.float32)
        p_pp = jnp.asarray(gt[max(j - 2, 0)][keep], jnp.float32)
        f_coarse = sparse_flow(jnp.asarray(flows_quarter[j - 1]), p_prev, scale=flow_scale)
        p_coarse = p_prev + f_coarse
        x_prev, ok_prev = extract_patches(g[j - 1], p_prev, patch_size)
        x_cur, ok_cur = extract_patches(g[j], p_coarse, patch_size)
        res = refine(x0_all[np.flatnonzero(keep)], x_prev, x_cur, f_coarse, p_prev - p_pp)
        ok = np.asarray(ok_prev & ok_cur)
        target = gt[j][keep][ok]
        e_coarse.append(np.linalg.norm(np.asarray(p_coarse)[ok] - target, axis=-1))
        e_ref.append(np.linalg.norm(np.asarray(p_coarse + res.offset)[ok] - target, axis=-1))
        p1, st, _ = cv2.calcOpticalFlowPyrLK(
            frames_u8[j - 1], frames_u8[j], np.asarray(p_prev)[ok].reshape(-1, 1, 2), None, **KLT_PARAMS
        )
        e = np.linalg.norm(p1.reshape(-1, 2) - target, axis=-1)
        e_klt.append(np.where(st.reshape(-1).astype(bool), e, np.inf))
    ec, er, ek = (np.concatenate(a) if a else np.zeros(0) for a in (e_coarse, e_ref, e_klt))
    if not len(er):
        return {k: float("nan") for k in ("coarse", "refined", "klt", "refined_p90", "klt_p90")} | {"n": 0.0}
    return {
        "coarse": float(np.median(ec)),
        "refined": float(np.median(er)),
        "klt": float(np.median(ek)),
        "refined_p90": float(np.percentile(er, 90)),
        "klt_p90": float(np.percentile(ek, 90)),
        "n": float(len(er)),
    }


def shifted_pair(image_hi: np.ndarray, shift: tuple[float, float], factor: int, size: tuple[int, int]) -> np.ndarray:
    """Frames ``(2, H, W)`` uint8: ``image_hi`` area-downsampled by ``factor`` from its top-left
    corner, and again from ``factor * shift`` high-resolution pixels further right/down.

    A scene point at ``p`` in frame 0 is at ``p - shift`` in frame 1, exactly (each low-resolution
    pixel is the mean of the same high-resolution block).  ``factor * shift`` must be integers.
    """
    H, W = size
    dx, dy = (round(factor * s) for s in shift)
    if not np.allclose((dx, dy), np.multiply(shift, factor)) or dx < 0 or dy < 0:
        raise ValueError(f"factor * shift must be non-negative integers, got {factor} * {shift}")
    need = (H * factor + dy, W * factor + dx)
    if image_hi.shape[0] < need[0] or image_hi.shape[1] < need[1]:
        raise ValueError(f"image {image_hi.shape[:2]} too small for {size} frames at factor {factor}, shift {shift}")
    img = image_hi.astype(np.float32)
    out = []
    for ox, oy in ((0, 0), (dx, dy)):
        crop = img[oy : oy + H * factor, ox : ox + W * factor]
        out.append(cv2.resize(crop, (W, H), interpolation=cv2.INTER_AREA))
    return np.clip(np.rint(np.stack(out)), 0, 255).astype(np.uint8)


def klt_two_frames(frames: np.ndarray, points: np.ndarray) -> np.ndarray:
    """OpenCV LK (VINS-Mono settings) from frame 0 to 1; lost points are NaN."""
    p1, st, _ = cv2.calcOpticalFlowPyrLK(
        frames[0], frames[1], points.reshape(-1, 1, 2).astype(np.float32), None, **KLT_PARAMS
    )
    p1 = p1.reshape(-1, 2).astype(np.float64)
    p1[~st.reshape(-1).astype(bool)] = np.nan
    return p1


def shifted_image(
    track: TrackFn,
    photo: np.ndarray,
    shifts: Sequence[float],
    *,
    factor: int = 4,
    upsample: int = 2,
    direction: tuple[float, float] = (1.0, 0.5),
    max_points: int = 100,
    border: int = 24,
    max_size: int = 320,
) -> dict[str, float]:
    """Median error of ``track`` and of OpenCV KLT on exactly shifted frames (:func:`shifted_pair`).

    ``photo (H, W)`` uint8 grayscale is resized by ``upsample`` (bicubic) into the high-resolution
    image, from which both frames are area-downsampled by ``factor`` (frames at
    ``upsample / factor`` of the photo's resolution, shifts in steps of ``1 / factor`` px).  Frame
    1 is shifted by ``s * direction`` px for each ``s`` in ``shifts``; the frame size (multiples of
    16, at most ``max_size``) is the largest the largest shift allows.  Points are GFTT corners of
    frame 0 (VINS-Mono settings) at least ``border`` px inside both frames.  Keys ``{method}@{s}``
    (median px; lost points count as infinite) and ``{method}@{s}/p90`` for ``method`` in
    ``kltnet``, ``klt``; ``n`` = points of the last shift; ``size`` = (H, W).
    """
    hi = cv2.resize(photo, None, fx=upsample, fy=upsample, interpolation=cv2.INTER_CUBIC) if upsample != 1 else photo
    smax = max(abs(s) for s in shifts)
    H = min(max_size, int((hi.shape[0] - factor * smax * abs(direction[1])) // factor) // 16 * 16)
    W = min(max_size, int((hi.shape[1] - factor * smax * abs(direction[0])) // factor) // 16 * 16)
    if H < 64 or W < 64:
        raise ValueError(f"photo {photo.shape} too small for shifts up to {smax} px")
    out: dict[str, float] = {"size_h": float(H), "size_w": float(W)}
    for s in shifts:
        d = (s * direction[0], s * direction[1])
        frames = shifted_pair(hi, d, factor, (H, W))
        pts = cv2.goodFeaturesToTrack(frames[0], max_points, 0.01, 10)
        pts = np.zeros((0, 2), np.float32) if pts is None else pts.reshape(-1, 2)
        inside = (
            (pts[:, 0] >= border + d[0])
            & (pts[:, 0] <= W - 1 - border)
            & (pts[:, 1] >= border + d[1])
            & (pts[:, 1] <= H - 1 - border)
        )
        pts = pts[inside]
        if not len(pts):
            raise ValueError(f"no corner far enough inside the {W}x{H} frames at shift {d}")
        target = pts - np.asarray(d, np.float32)
        for name, fn in (("kltnet", track), ("klt", klt_two_frames)):
            e = np.linalg.norm(np.asarray(fn(frames, pts), np.float64) - target, axis=-1)
            e = np.where(np.isfinite(e), e, np.inf)
            out[f"{name}@{s:g}"] = float(np.median(e))
            out[f"{name}@{s:g}/p90"] = float(np.percentile(e, 90))
        out["n"] = float(len(pts))
    return out


ProbeSequence = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]
"""``(grays (T, H, W) float32, frames_u8 (T, H, W) uint8 gray, flows_quarter (T-1, h4, w4, 2),
gt (T, P, 2), visible (T, P))`` of one held-out sequence."""


def load_probe_sequences(data, flow_fn, sequences: int = 2, frames: int = 24) -> list[ProbeSequence]:
    """The first ``sequences`` sequences of a data_gen dataset, cut to ``frames``, with their
    coarse flows from ``flow_fn(gray0, gray1) -> (h4, w4, 2)``: the fixed batch a training run probes."""
    import data_gen
    from kltnet_jax.ops import to_gray

    ds = data_gen.Dataset(data)
    if len(ds) == 0:
        raise ValueError(f"probe data {data} holds no sequences")
    out = []
    for i in range(min(sequences, len(ds))):
        rgb = ds.sequence(i).frames[:frames]
        tr = ds.tracks(i)
        grays = np.asarray(to_gray(rgb))
        flows = np.stack([np.asarray(flow_fn(grays[j], grays[j + 1])) for j in range(len(grays) - 1)])
        u8 = np.stack([to_gray(f, "uint8") for f in rgb])
        out.append((grays, u8, flows, tr.tracks[:frames].astype(np.float32), tr.visible[:frames]))
    return out


def training_probe(model, sequences: list[ProbeSequence], *, flow_scale: int = 4, max_points: int = 100):
    """``eval_fn(params, step) -> dict`` for :func:`kltnet_jax.train.fit`: the identical-triplet
    probe on frame-0 patches of ``sequences`` and the one-step-from-GT probe on all their frames.

    Keys (logged with fit's ``eval/`` prefix): ``identical_median``, ``identical_std``
    (mean of the per-axis scatter), ``one_step_coarse``, ``one_step_refined``, ``one_step_klt``
    (px; sequence-weighted means of per-sequence medians).
    """
    import jax

    r = model.config.patch_size
    patches = []
    for grays, _, _, gt, vis in sequences:
        H, W = grays.shape[1:]
        p = gt[0][vis[0]]
        m = (r - 1) // 2 + 1
        p = p[(p[:, 0] >= m) & (p[:, 0] <= W - 1 - m) & (p[:, 1] >= m) & (p[:, 1] <= H - 1 - m)][:max_points]
        x, _ = extract_patches(jnp.asarray(grays[0]), jnp.asarray(p, jnp.float32), r)
        patches.append(np.asarray(x))
    patches = np.concatenate(patches)
    if not len(patches):
        raise ValueError("training_probe: no GT track of frame 0 lies inside the images of the probe sequences")
    sequences = [s for s in sequences if s[4][0].any()]

    def eval_fn(params, step):
        refine = jax.jit(lambda *a: model.apply(params, *a))
        ident = identical_triplets(refine, patches)
        steps = [one_step_from_gt(refine, *s, flow_scale=flow_scale, patch_size=r) for s in sequences]
        steps = [s for s in steps if s["n"] > 0]
        n = np.array([s["n"] for s in steps])
        mean = lambda k: float(np.sum([s[k] * s["n"] for s in steps]) / max(n.sum(), 1))  # noqa: E731
        return {
            "identical_median": ident["median"],
            "identical_std": 0.5 * (ident["std_x"] + ident["std_y"]),
            "one_step_coarse": mean("coarse"),
            "one_step_refined": mean("refined"),
            "one_step_klt": mean("klt"),
        }

    return eval_fn
