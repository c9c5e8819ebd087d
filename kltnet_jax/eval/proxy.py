"""Downstream-estimator proxy: what the confidence weights buy a least-squares estimator.

The paper measures its weights by the ATE of a VIO system (C++, out of scope here).  What a VIO
does with them is weighted least squares over tracked observations, so this module measures two
such estimates directly, with ground-truth geometry standing in for the rest of the system:

(a) :func:`triangulation_errors` -- each tracked point is triangulated from its tracked
    observations with the ground-truth camera poses; the error is the distance to the true 3-D
    point.
(b) :func:`pnp_errors` -- each frame's camera pose is estimated by weighted Gauss-Newton PnP
    (:func:`kltnet_jax.eval.pnp.weighted_pnp`) from the tracked observations of points whose 3-D
    positions are known (the ground truth); the error is the pose error.

Each is computed in four variants, so the effect of the weights is separated from the effect of
rejecting observations:

==================  ===================================  =========================================
variant             weights in the cost                  observations used
==================  ===================================  =========================================
``identity``        W = I                                every live observation
``weighted``        the tracker's W                      every live observation
``identity_rej``    W = I                                those with normalised scale >= threshold
``weighted_rej``    the tracker's W                      those with normalised scale >= threshold
==================  ===================================  =========================================

"Normalised scale" of an observation is ``trace(W)`` divided by the median ``trace(W)`` of the
sequence's live observations: invariant to the tracker's global calibration and to the
isotropic (``s I``, trace ``2 s``) vs anisotropic (trace ``s``) parameterisations.  For trackers
with W = I nothing is rejected and all four variants coincide.

Conventions: pixel positions ``(x, y)`` with pixel centres at integers; ``weights`` are for
residuals in **normalised image coordinates** (``K^-1 [u, v, 1]``), as ``TrackResult.weights``;
``T_world_cam`` camera-to-world poses (what data_gen stores).  A track is live in frame ``j`` while
``valid`` has been True in every frame up to ``j`` (a lost track never comes back, as in
:mod:`kltnet_jax.eval.metrics`).  Frame 0 is skipped by default: it is the given detection (exact
in synthetic data) and carries no predicted weight.

Every function here is a pure function of NumPy arrays.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence

import jax
import numpy as np

from kltnet_jax import geometry
from kltnet_jax.eval.pnp import pose_error, weighted_pnp

VARIANTS = ("identity", "weighted", "identity_rej", "weighted_rej")

TRI_ITERATIONS = 10
"""Gauss-Newton updates after the DLT.  The proxy measures the minimiser of the weighted cost (what a
bundle adjustment converges to), not the paper's two-step training solver: ten updates from the DLT
point converge to machine precision on well-posed tracks."""

TRI_DAMPING = 1e-6
"""Damping of the normal matrix.  Small against its eigenvalues (normalised coordinates, weights of
order one: even the depth direction of a track with ~1 degree of parallax is above 1e-5) so that it
does not bias the minimiser, and so that, as for the true minimiser, a global scale of all W
changes nothing; non-zero only to keep degenerate tracks finite."""


def _live(valid: np.ndarray) -> np.ndarray:
    return np.cumprod(np.asarray(valid, bool), axis=0).astype(bool)


def normalised_scale(weights: np.ndarray, use: np.ndarray) -> np.ndarray:
    """``trace(W)`` of every observation divided by the median trace over the ``use`` mask.

    ``weights (T, P, 2, 2)``, ``use (T, P)`` bool; returns ``(T, P)`` float64 (NaN where the
    trace is not finite; all ones when ``use`` selects nothing)."""
    tr = np.trace(np.asarray(weights, np.float64), axis1=-2, axis2=-1)
    sel = tr[np.asarray(use, bool) & np.isfinite(tr)]
    med = np.median(sel) if sel.size else 1.0
    return tr / med if med > 0 else np.ones_like(tr)


def _masks(valid, weights, track_mask, first_frame, reject_scale):
    T, P = np.asarray(valid).shape
    use = _live(valid)
    use[:first_frame] = False
    if track_mask is not None:
        use &= np.asarray(track_mask, bool)[None, :]
    W = np.asarray(weights, np.float64)
    finite = np.all(np.isfinite(W), axis=(-2, -1))
    use &= finite
    ns = normalised_scale(W, use)
    keep = use & (ns >= reject_scale)
    return use, keep, np.where(finite[..., None, None], W, 0.0)


def triangulation_errors(
    tracks: np.ndarray,
    valid: np.ndarray,
    weights: np.ndarray,
    K: np.ndarray,
    T_world_cam: np.ndarray,
    points_world: np.ndarray,
    track_mask: np.ndarray | None = None,
    *,
    reject_scale: float = 0.25,
    first_frame: int = 1,
    min_views: int = 2,
) -> dict[str, np.ndarray]:
    """Per-track 3-D error of points triangulated with ground-truth poses.

    Args:
      tracks: ``(T, P, 2)`` tracked pixel positions.
      valid: ``(T, P)`` tracker validity (live = valid in every frame so far).
      weights: ``(T, P, 2, 2)`` weights for normalised-coordinate residuals.
      K: ``(3, 3)`` intrinsics.
      T_world_cam: ``(T, 4, 4)`` ground-truth camera-to-world poses.
      points_world: ``(P, 3)`` ground-truth 3-D points.
      track_mask: ``(P,)`` tracks to evaluate (e.g. ``metrics.evaluated_tracks(gt_visible)``);
        None evaluates all.
      reject_scale: observations whose normalised scale (module docstring) is below this are
        dropped in the ``*_rej`` variants.
      first_frame: first frame whose observations are used (1: skip the detection frame).
      min_views: a track needs this many observations in every variant to be scored.

    Returns:
      A dict of ``(P_scored,)`` float64 arrays over the scored tracks (those with at least
      ``min_views`` observations and a valid triangulation in all four variants), in track order:

      - ``"<variant>/err"`` for each variant of :data:`VARIANTS`: distance between the triangulated
        and the true point (world units, metres for data_gen).
      - ``"<variant>/rel_err"``: that distance divided by the true point's distance from the
        camera centre of frame 0 (dimensionless; comparable across scene scales).
      - ``"track"``: index of each scored track in ``0..P-1`` (as float64).
      - ``"n_obs"``: observations used per track without rejection.
      - ``"n_obs_rej"``: observations used per track with rejection.
    """
    tracks = np.asarray(tracks, np.float64)
    T, P = tracks.shape[:2]
    use, keep, W = _masks(valid, weights, track_mask, first_frame, reject_scale)
    K = np.asarray(K, np.float64)
    T_cw = np.linalg.inv(np.asarray(T_world_cam, np.float64))
    R, t = T_cw[:, :3, :3], T_cw[:, :3, 3]
    x = geometry.pixel_to_normalized(np.where(np.isfinite(tracks), tracks, 0.0), K)
    eye = np.broadcast_to(np.eye(2), W.shape)
    # Tracks on the batch axis, frames on the views axis.
    xs = np.swapaxes(x, 0, 1)
    Rs = np.broadcast_to(R[None], (P,) + R.shape)
    ts = np.broadcast_to(t[None], (P,) + t.shape)
    points, ok = {}, np.ones(P, bool)
    with jax.enable_x64(True):
        for name, Wv, m in (
            ("identity", eye, use),
            ("weighted", W, use),
            ("identity_rej", eye, keep),
            ("weighted_rej", W, keep),
        ):
            if P == 0:
                points[name] = np.zeros((0, 3))
                continue
            res = geometry.triangulate_result(
                xs,
                Rs,
                ts,
                np.swapaxes(Wv, 0, 1),
                np.swapaxes(m, 0, 1),
                iterations=TRI_ITERATIONS,
                damping=TRI_DAMPING,
            )
            points[name] = np.asarray(res.point, np.float64)
            ok &= np.asarray(res.valid) & (m.sum(axis=0) >= min_views) & np.all(np.isfinite(points[name]), axis=1)
    idx = np.flatnonzero(ok)
    X_gt = np.asarray(points_world, np.float64)[idx]
    centre0 = np.asarray(T_world_cam, np.float64)[0, :3, 3]
    dist = np.linalg.norm(X_gt - centre0, axis=1)
    out: dict[str, np.ndarray] = {}
    for name in VARIANTS:
        err = np.linalg.norm(points[name][idx] - X_gt, axis=1)
        out[f"{name}/err"] = err
        out[f"{name}/rel_err"] = err / np.maximum(dist, 1e-12)
    out["track"] = idx.astype(np.float64)
    out["n_obs"] = use.sum(axis=0)[idx].astype(np.float64)
    out["n_obs_rej"] = keep.sum(axis=0)[idx].astype(np.float64)
    return out


def pnp_errors(
    tracks: np.ndarray,
    valid: np.ndarray,
    weights: np.ndarray,
    K: np.ndarray,
    T_world_cam: np.ndarray,
    points_world: np.ndarray,
    track_mask: np.ndarray | None = None,
    *,
    reject_scale: float = 0.25,
    first_frame: int = 1,
    min_points: int = 6,
    iterations: int = 10,
) -> dict[str, np.ndarray]:
    """Per-frame pose error of weighted Gauss-Newton PnP from the tracked observations.

    For each frame ``j >= first_frame`` the world-to-camera pose is estimated from the live tracked
    observations of the ``track_mask`` tracks and their ground-truth 3-D points.  Gauss-Newton
    starts from the ground-truth pose and runs ``iterations`` updates: the proxy measures where
    the weighted cost has its minimum, not how an initialiser copes with outliers.

    Arguments as :func:`triangulation_errors`; ``min_points`` is the fewest observations a frame
    needs in every variant to be scored (PnP needs at least 4).

    Returns:
      A dict of ``(F_scored,)`` float64 arrays over the scored frames (enough observations in all
      four variants and a finite estimate in each):

      - ``"<variant>/rot_deg"``: rotation error in degrees.
      - ``"<variant>/trans"``: camera-centre error (world units, metres for data_gen).
      - ``"frame"``: frame index of each scored frame (as float64).
      - ``"n_obs"``, ``"n_obs_rej"``: observations used per frame without and with rejection.
    """
    if min_points < 4:
        raise ValueError(f"min_points must be >= 4 for PnP, got {min_points}")
    tracks = np.asarray(tracks, np.float64)
    T = tracks.shape[0]
    use, keep, W = _masks(valid, weights, track_mask, first_frame, reject_scale)
    use &= np.all(np.isfinite(tracks), axis=-1)
    keep &= use
    K = np.asarray(K, np.float64)
    X_all = np.asarray(points_world, np.float64)
    T_cw = np.linalg.inv(np.asarray(T_world_cam, np.float64))
    x_all = geometry.pixel_to_normalized(np.where(np.isfinite(tracks), tracks, 0.0), K)
    rows: dict[str, list[float]] = {k: [] for k in ("frame", "n_obs", "n_obs_rej")}
    for name in VARIANTS:
        rows[f"{name}/rot_deg"], rows[f"{name}/trans"] = [], []
    for j in range(first_frame, T):
        if use[j].sum() < min_points or keep[j].sum() < min_points:
            continue
        R_gt, t_gt = T_cw[j, :3, :3], T_cw[j, :3, 3]
        errs = {}
        for name, m, weighted in (
            ("identity", use[j], False),
            ("weighted", use[j], True),
            ("identity_rej", keep[j], False),
            ("weighted_rej", keep[j], True),
        ):
            R, t = weighted_pnp(X_all[m], x_all[j, m], W[j, m] if weighted else None, R_gt, t_gt, iterations=iterations)
            if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
                break
            errs[name] = pose_error(R, t, R_gt, t_gt)
        if len(errs) < len(VARIANTS):
            continue
        rows["frame"].append(j)
        rows["n_obs"].append(use[j].sum())
        rows["n_obs_rej"].append(keep[j].sum())
        for name, (rot, tr) in errs.items():
            rows[f"{name}/rot_deg"].append(rot)
            rows[f"{name}/trans"].append(tr)
    return {k: np.asarray(v, np.float64) for k, v in rows.items()}


def concat_errors(parts: Iterable[Mapping[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Concatenate per-sequence outputs of :func:`triangulation_errors` or :func:`pnp_errors`."""
    parts = list(parts)
    if not parts:
        return {}
    return {k: np.concatenate([np.asarray(p[k]) for p in parts]) for k in parts[0]}


def summarize_errors(errors: Mapping[str, np.ndarray], keys: Sequence[str] | None = None) -> dict[str, float]:
    """Medians and means of per-item errors (one or many sequences, :func:`concat_errors`).

    For every error key ``"<variant>/<quantity>"`` of ``errors`` (or those named in ``keys``)
    returns ``"<variant>/<quantity>_median"`` and ``"<variant>/<quantity>_mean"`` (NaN when no item
    was scored), and ``"n"``: the number of scored items (tracks or frames).
    """
    keys = [k for k in errors if "/" in k] if keys is None else list(keys)
    out: dict[str, float] = {}
    for k in keys:
        v = np.asarray(errors[k], np.float64)
        out[f"{k}_median"] = float(np.median(v)) if v.size else float("nan")
        out[f"{k}_mean"] = float(np.mean(v)) if v.size else float("nan")
    first = next(iter(errors.values()), np.zeros(0))
    out["n"] = int(np.asarray(first).size)
    return out


def triangulation_proxy(*args, **kwargs) -> dict[str, float]:
    """:func:`summarize_errors` of :func:`triangulation_errors` (same arguments): the keys
    ``"<variant>/err_median"``, ``"<variant>/err_mean"``, ``"<variant>/rel_err_median"``,
    ``"<variant>/rel_err_mean"`` for each variant and ``"n"`` (scored tracks)."""
    e = triangulation_errors(*args, **kwargs)
    return summarize_errors(e, [f"{v}/{q}" for v in VARIANTS for q in ("err", "rel_err")])


def pnp_proxy(*args, **kwargs) -> dict[str, float]:
    """:func:`summarize_errors` of :func:`pnp_errors` (same arguments): the keys
    ``"<variant>/rot_deg_median"``, ``"<variant>/rot_deg_mean"``, ``"<variant>/trans_median"``,
    ``"<variant>/trans_mean"`` for each variant and ``"n"`` (scored frames)."""
    e = pnp_errors(*args, **kwargs)
    return summarize_errors(e, [f"{v}/{q}" for v in VARIANTS for q in ("rot_deg", "trans")])
