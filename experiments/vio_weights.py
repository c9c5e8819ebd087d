"""Do weights reach the estimator?  Ground-truth tracks plus anisotropic pixel noise of known
covariance Sigma (a random orientation per track), fed to the VIO back end once with W = Sigma^-1
and once with W = I (scaled to the same mean information); mean ATE over noise seeds.

    python -m experiments.vio_weights --out runs/vio_weights [--frames 200 --width 640 --height 480 --seeds 5]

Writes ``vio_weights.json`` and ``vio_weights.md`` in ``--out``.  The sequence is data_gen's
``vio`` preset (seed 0), written once to ``--out/seq``.

Expected (2026-12-16, ``experiments/results/vio_2026-12-16/``): mean ATE SE(3) 3.2 cm with
W = Sigma^-1 against 8.6 cm with the isotropic W of the same trace (4 seeds).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

import data_gen as dg
from data_gen.euroc import read_euroc
from data_gen.euroc_write import write_euroc_sequence
from kltnet_jax import vio
from kltnet_jax.tracker import TrackerOutput


class NoisyGroundTruth:
    """GT tracks with per-track anisotropic Gaussian noise: sigmas ``(major, minor)`` px along a
    random direction; W is Sigma^-1 (``weighted``) or the isotropic matrix of equal trace."""

    def __init__(self, seq_dir: Path, seed: int, major: float, minor: float, weighted: bool):
        _, tr = dg.load_euroc_extras(read_euroc(seq_dir))
        self.tracks, self.visible = tr.tracks, tr.visible
        T, P = self.visible.shape
        rng = np.random.default_rng(seed)
        ang = rng.uniform(0, np.pi, P)
        R = np.stack([np.stack([np.cos(ang), -np.sin(ang)], -1), np.stack([np.sin(ang), np.cos(ang)], -1)], -2)
        S = R @ np.diag([major**2, minor**2]) @ np.swapaxes(R, -1, -2)  # (P, 2, 2) covariance
        L = np.linalg.cholesky(S)
        self.noise = np.einsum("pij,tpj->tpi", L, rng.normal(size=(T, P, 2)))
        W = np.linalg.inv(S)
        if not weighted:
            W = np.broadcast_to(np.eye(2) * np.trace(W, axis1=-2, axis2=-1)[:, None, None] / 2, W.shape)
        self.W = W.astype(np.float32)

    def _out(self, j):
        P = self.tracks.shape[1]
        pos = (self.tracks[j] + self.noise[j]).astype(np.float32)
        return TrackerOutput(
            np.arange(P, dtype=np.int32), pos, self.W.copy(), self.visible[j].copy(), np.zeros(P, bool)
        )

    def init(self, frame):
        return 0, self._out(0)

    def step(self, j, frame):
        return j + 1, self._out(j + 1)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--major", type=float, default=3.0, help="noise sigma along the major axis, px")
    ap.add_argument("--minor", type=float, default=0.3, help="noise sigma along the minor axis, px")
    a = ap.parse_args(argv)
    seq = a.out / "seq"
    if not (seq / "mav0").is_dir():
        write_euroc_sequence(seq, dg.preset("vio", sequences=1, frames=a.frames, width=a.width, height=a.height), 0)
    rows = {"W = Sigma^-1": [], "W = I (same trace)": []}
    for s in range(a.seeds):
        for name, weighted in (("W = Sigma^-1", True), ("W = I (same trace)", False)):
            fe = NoisyGroundTruth(seq, s, a.major, a.minor, weighted)
            # sigma_px = 1: W is already the pixel information.
            sequence = read_euroc(seq)
            run = vio.run_sequence(sequence, fe, vio.SequenceRunConfig(sigma_px=1.0), label=name)
            m = vio.write_sequence_run(a.out / f"{'w' if weighted else 'i'}_{s}", sequence, run, {"sequence": str(seq)})
            rows[name].append(m["keyframes"]["ate_se3_rmse_m"])
    result = {
        "args": {k: str(v) for k, v in vars(a).items()},
        "ate_se3_rmse_m": rows,
        "mean": {k: float(np.mean(v)) for k, v in rows.items()},
    }
    (a.out / "vio_weights.json").write_text(json.dumps(result, indent=2) + "\n")
    md = [
        f"GT tracks + anisotropic noise (sigma {a.major} / {a.minor} px), vio preset {a.width}x{a.height}, "
        f"{a.frames} frames, {a.seeds} noise seeds\n",
        "| W | mean ATE SE(3) (m) | per seed |",
        "|---|---:|---|",
    ]
    md += [f"| {k} | {np.mean(v):.4f} | {', '.join(f'{x:.4f}' for x in v)} |" for k, v in rows.items()]
    (a.out / "vio_weights.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
