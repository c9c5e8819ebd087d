"""Real image pairs with exact ground truth, tracked by KLTNet and OpenCV KLT from the same corners.

``python -m experiments.real_pairs --out runs/real_pairs`` writes ``results.json`` and
``results.md``: per set, the share of corners tracked to within 1 px and 3 px of the truth (a
lost point counts as a miss), over all corners and over those within 15 px of the border.

Sets (none is used in training):

- ``motorcycle``: scikit-image's Middlebury 2014 stereo pair, left -> right (GT from disparity;
  up to ~60 px of motion).
- ``<photo>/<change>``: a scikit-image photograph of data_gen's evaluation texture pool
  (``camera``, ``chelsea``, ``gravel``: never a training texture; the probes' astronaut, coffee
  and rocket are left out) and the same view under a known homography
  (a 2 deg rotation, 2% zoom and a (3.3, -2.1) px shift), with Oxford-style photometric changes of
  the second image: ``none``, ``illumination`` (gain 0.55, gamma 1.3), ``blur`` (Gaussian,
  sigma 1.5 px), ``jpeg`` (quality 15), ``noise`` (Gaussian, sigma 8 grey levels).

Corners: up to 300 GFTT corners (quality 0.01, 7 px apart) to 1 px of the border, as both
front ends detect them; a corner whose true position leaves the image (1 px inside) is not
counted.  Expected with the shipped weights (2026-12-24, 2-core AMD EPYC): see
``docs/RESULTS.md`` ("Real image pairs").

Expected (shipped tracker, 2-core x86-64 CPU, 2026-12-24,
``experiments/results/real_pairs_2026-12-24/default_coarse_lk/``): motorcycle within 1 / 3 px
KLTNet 61.4 / 73.0%, OpenCV KLT 60.6 / 71.0%; the fifteen photograph sets within 1 px, mean
KLTNet 99.7%, KLT 80.2% (KLT loses the illumination changes: 0-11%).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np
import tyro

from experiments._trackers import make_tracker, write_results

PHOTOS = ("camera", "chelsea", "gravel")
CHANGES = ("none", "illumination", "blur", "jpeg", "noise")
BORDER_ZONE_PX = 15.0


@dataclasses.dataclass(frozen=True)
class Args:
    out: Path = Path("runs/real_pairs")
    """Output directory."""
    refiner: str = "refiner"
    """Shipped refiner name (``kltnet_jax.pretrained.PRETRAINED_REFINERS``) or a ``.msgpack`` export
    (with the shipped LK readout of ``refiner`` when ``lk_readout``)."""
    flow_weights: Path | None = None
    """CoarseFlowNet weights (None: the shipped ones)."""
    lk_readout: bool = True
    """For a ``.msgpack`` refiner: run it with the shipped tracker's LK readout fields."""
    coarse_lk: bool = True
    """``TrackerConfig.coarse_lk``: a half-resolution LK level before the refiner."""
    corners: int = 300
    seed: int = 0
    """Seed of the noise change."""


def _gray(img: np.ndarray) -> np.ndarray:
    return img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)


def _homography(W: int, H: int) -> np.ndarray:
    c = np.array([(W - 1) / 2, (H - 1) / 2])
    a, s = np.radians(2.0), 1.02
    A = s * np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    Hm = np.eye(3)
    Hm[:2, :2] = A
    Hm[:2, 2] = c - A @ c + np.array([3.3, -2.1])
    return Hm


def _change(img: np.ndarray, kind: str, rng: np.random.Generator) -> np.ndarray:
    f = img.astype(np.float64)
    if kind == "illumination":
        f = 255.0 * (0.55 * f / 255.0) ** 1.3
    elif kind == "blur":
        f = cv2.GaussianBlur(f, (0, 0), 1.5)
    elif kind == "jpeg":
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 15])
        assert ok
        return cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    elif kind == "noise":
        f = f + rng.normal(0, 8.0, f.shape)
    elif kind != "none":
        raise ValueError(kind)
    return np.clip(np.rint(f), 0, 255).astype(np.uint8)


def pairs(seed: int = 0):
    """``(name, frame0, frame1, gt_fn)`` with ``gt_fn(points (N, 2)) -> (true positions, known)``."""
    import skimage.data

    import data_gen

    m = data_gen.motorcycle_pair(16)
    flow, valid = m.flow, m.valid

    def gt_stereo(p):
        ij = np.rint(p).astype(int)
        ok = valid[ij[:, 1], ij[:, 0]]
        return p + flow[ij[:, 1], ij[:, 0]], ok

    yield "motorcycle", _gray(m.frame0), _gray(m.frame1), gt_stereo
    rng = np.random.default_rng(seed)
    for name in PHOTOS:
        img = _gray(np.asarray(getattr(skimage.data, name)()))
        H, W = img.shape
        Hm = _homography(W, H)
        # The second view of the same scene: the photograph warped (pixels that come from
        # outside it are replicated, and corners landing there are out of view anyway).
        warped = cv2.warpPerspective(img, Hm, (W, H), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)

        def gt_h(p, Hm=Hm, W=W, H=H):
            q = np.c_[p, np.ones(len(p))] @ Hm.T
            q = q[:, :2] / q[:, 2:]
            # Known where the point's source region is inside the photograph.
            return q, np.ones(len(p), bool)

        for kind in CHANGES:
            yield f"{name}/{kind}", img, _change(warped, kind, rng), gt_h


def _score(tracks1, valid1, gt, known, near) -> dict:
    err = np.linalg.norm(tracks1 - gt, axis=1)
    hit1 = valid1 & (err <= 1.0)
    hit3 = valid1 & (err <= 3.0)
    out = {
        "corners": int(known.sum()),
        "within_1px": float(hit1[known].mean()),
        "within_3px": float(hit3[known].mean()),
        "lost": float((~valid1)[known].mean()),
    }
    sel = known & near
    out.update(border_corners=int(sel.sum()), border_within_1px=float(hit1[sel].mean()) if sel.any() else None)
    return out


def run(args: Args) -> dict:
    from kltnet_jax.eval.baselines import klt_track

    tracker = make_tracker(args.refiner, args.flow_weights, args.coarse_lk, args.lk_readout)
    rows = {}
    for name, f0, f1, gt_fn in pairs(args.seed):
        H, W = f0.shape
        mask = np.full((H, W), 255, np.uint8)
        mask[0], mask[-1], mask[:, 0], mask[:, -1] = 0, 0, 0, 0
        p = cv2.goodFeaturesToTrack(f0, args.corners, 0.01, 7, mask=mask).reshape(-1, 2).astype(np.float32)
        gt, known = gt_fn(p.astype(np.float64))
        # In view: 1 px inside (kltnet_jax.ops.in_border's rule, written out so that the script
        # also runs on versions of the library without it, for before/after tables).
        known &= (gt[:, 0] >= 0.5) & (gt[:, 0] < W - 1.5) & (gt[:, 1] >= 0.5) & (gt[:, 1] < H - 1.5)
        edge = np.minimum.reduce([p[:, 0], p[:, 1], W - 1 - p[:, 0], H - 1 - p[:, 1]])
        near = edge < BORDER_ZONE_PX
        frames = np.stack([f0, f1])
        net = tracker.track(frames, p)
        klt = klt_track(frames, p)
        rows[name] = {
            "kltnet": _score(net.tracks[1], net.valid[1], gt, known, near),
            "klt": _score(klt.tracks[1], klt.valid[1], gt, known, near),
        }
        print(name, {k: round(v["within_1px"], 3) for k, v in rows[name].items()}, flush=True)
    return {
        "refiner": args.refiner,
        "flow_weights": None if args.flow_weights is None else str(args.flow_weights),
        "rows": rows,
    }


def table(res: dict) -> str:
    lines = [
        "| set | corners (near border) | KLTNet 1 px | KLT 1 px | KLTNet 3 px | KLT 3 px | KLTNet / KLT 1 px, "
        "near border |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for name, r in res["rows"].items():
        n, k = r["kltnet"], r["klt"]
        b = "n/a" if n["border_within_1px"] is None else f"{n['border_within_1px']:.2f} / {k['border_within_1px']:.2f}"
        lines.append(
            f"| {name} | {n['corners']} ({n['border_corners']}) | {n['within_1px']:.3f} | {k['within_1px']:.3f} | "
            f"{n['within_3px']:.3f} | {k['within_3px']:.3f} | {b} |"
        )
    return "\n".join(lines) + "\n"


def main() -> None:
    args = tyro.cli(Args)
    res = run(args)
    write_results(args.out, res, table(res))


if __name__ == "__main__":
    main()
