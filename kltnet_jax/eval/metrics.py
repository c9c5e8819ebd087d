"""Tracking metrics as plain NumPy functions (paper, "Evaluation of feature tracking").

Protocol: a sub-sequence starts where features were detected (frame 0); GT tracks that become
occluded or leave the image anywhere in the sub-sequence are filtered out (``gt_visible`` must be
True in every frame for a track to be evaluated); frame 0 is the given detection and is not scored.
A predicted track that was lost (``pred_valid`` False) counts as a miss from then on: its error is
``inf``.
"""

from __future__ import annotations

import numpy as np

DEFAULT_THRESHOLDS = np.round(np.arange(0.5, 10.0001, 0.5), 4)
TAPVID_THRESHOLDS = (1.0, 2.0, 4.0, 8.0, 16.0)


def evaluated_tracks(gt_visible: np.ndarray) -> np.ndarray:
    """``(P,)`` bool: tracks whose ground truth is visible in every frame."""
    return np.all(np.asarray(gt_visible, bool), axis=0)


def tracking_errors(pred: np.ndarray, pred_valid: np.ndarray, gt: np.ndarray, gt_visible: np.ndarray) -> np.ndarray:
    """Per-observation pixel errors ``(T-1, P_eval)`` for frames 1..T-1 of evaluated tracks.

    ``pred, gt (T, P, 2)``; ``pred_valid, gt_visible (T, P)``.  Lost predictions are ``inf``.
    """
    pred, gt = np.asarray(pred, np.float64), np.asarray(gt, np.float64)
    if pred.shape != gt.shape or pred.ndim != 3 or pred.shape[-1] != 2:
        raise ValueError(f"pred and gt must both be (T, P, 2), got {pred.shape} and {gt.shape}")
    keep = evaluated_tracks(gt_visible)
    err = np.linalg.norm(pred - gt, axis=-1)
    # A lost track stays a miss even if a tracker reports it valid again later.
    alive = np.cumprod(np.asarray(pred_valid, bool), axis=0).astype(bool)
    err = np.where(alive & np.isfinite(err), err, np.inf)
    return err[1:, keep]


def precision_curve(errors: np.ndarray, thresholds=DEFAULT_THRESHOLDS) -> dict[str, np.ndarray]:
    """Share of evaluated observations with error strictly below each threshold.

    Returns ``{"thresholds": (K,), "precision": (K,)}``; an empty evaluation gives NaN precision.
    """
    e = np.asarray(errors, np.float64).reshape(-1)
    thr = np.asarray(thresholds, np.float64)
    if e.size == 0:
        return {"thresholds": thr, "precision": np.full(thr.shape, np.nan)}
    return {"thresholds": thr, "precision": (e[None, :] < thr[:, None]).mean(axis=1)}


def average_precision(errors: np.ndarray, thresholds=TAPVID_THRESHOLDS) -> float:
    """TAP-Vid's ``delta^x_avg``: the mean over 1, 2, 4, 8, 16 px of the share within threshold."""
    return float(np.mean(precision_curve(errors, thresholds)["precision"]))


def temporal_errors(errors: np.ndarray, n_intervals: int = 5) -> dict[str, np.ndarray]:
    """Split frames 1..T-1 into ``n_intervals`` equal intervals (``np.array_split``) and give, per
    interval, the median and quartiles of the errors.

    Quantiles use the ``inverted_cdf`` rule (an order statistic, no interpolation), so a lost
    track's ``inf`` raises a quantile only when more than that share of observations is lost.
    Returns ``{"start", "stop" (frame indices, stop exclusive), "q25", "median", "q75",
    "lost_share"}``, each ``(n_intervals,)``.
    """
    e = np.asarray(errors, np.float64)
    n_frames = e.shape[0]
    if n_frames < n_intervals:
        raise ValueError(f"need at least {n_intervals} scored frames, got {n_frames}")
    chunks = np.array_split(np.arange(n_frames), n_intervals)
    out = {k: np.full(n_intervals, np.nan) for k in ("q25", "median", "q75", "lost_share")}
    out["start"] = np.array([c[0] + 1 for c in chunks])
    out["stop"] = np.array([c[-1] + 2 for c in chunks])
    for i, c in enumerate(chunks):
        v = e[c].reshape(-1)
        if v.size == 0:
            continue
        q = np.quantile(v, [0.25, 0.5, 0.75], method="inverted_cdf")
        out["q25"][i], out["median"][i], out["q75"][i] = q
        out["lost_share"][i] = np.mean(~np.isfinite(v))
    return out


def survival(pred_valid: np.ndarray, gt_visible: np.ndarray) -> np.ndarray:
    """``(T,)`` share of evaluated tracks still alive (never lost up to and including frame t)."""
    keep = evaluated_tracks(gt_visible)
    alive = np.cumprod(np.asarray(pred_valid, bool), axis=0).astype(bool)[:, keep]
    if alive.shape[1] == 0:
        return np.full(alive.shape[0], np.nan)
    return alive.mean(axis=1)


def summarize(pred: np.ndarray, pred_valid: np.ndarray, gt: np.ndarray, gt_visible: np.ndarray) -> dict[str, float]:
    """Headline numbers: precision at 1/2/3/5 px, TAP-Vid AP, first/last-interval median error,
    final survival, and how many tracks/observations were evaluated."""
    err = tracking_errors(pred, pred_valid, gt, gt_visible)
    prec = precision_curve(err, (1.0, 2.0, 3.0, 5.0))["precision"]
    out = {f"prec@{t:g}px": float(p) for t, p in zip((1, 2, 3, 5), prec)}
    out["ap_tapvid"] = average_precision(err)
    if err.shape[0] >= 5:
        te = temporal_errors(err)
        out["median_first"] = float(te["median"][0])
        out["median_last"] = float(te["median"][-1])
    out["survival_final"] = float(survival(pred_valid, gt_visible)[-1])
    out["n_tracks"] = int(err.shape[1])
    out["n_obs"] = int(err.size)
    return out
