"""One config per table row of the paper's ablations, each a variant of one base config.

Rows (``ROW_NAMES``), grouped into the tables the runner writes (``TABLES``):

- ``main`` (paper Table III, R1-R6): R1 CoarseFlowNet only; R2 + TriPatchRefiner with W = I;
  R3/R4 isotropic/anisotropic weights supervised by reprojection NLL; R5/R6 isotropic/anisotropic
  weights supervised through differentiable triangulation (R6 is the paper's KLTNet and the base).
- ``patches`` (paper Table IV): ``P-two`` is R6 without the reference patch X0, against R6; read
  the short (first fifth of the frames) and long (last fifth) interval medians.
- ``solver``: R6 trained with the implicit adjoint (``S-implicit``), with 1 or 5 Gauss-Newton
  updates (``S-gn1``, ``S-gn5``) and with damping 0.01 or 1 (``S-damp0.01``, ``S-damp1``).
- ``nll``: R3/R4 with the reprojection-NLL term weighted 10x lower (``R3-nll0.005``,
  ``R4-nll0.005``, lambda_nll 0.005 instead of 0.05), beside R3, R4 and R6: whether the NLL rows
  fail because the strategy is weak or because its term crowds the offset loss out of the clipped
  update.
- ``tracks`` (paper R7-R9): the estimator proxy of R6 from its first 150/100/50/25 evaluated tracks
  per sequence (``N150`` ... ``N25``); tracking itself is shared with R6 (the offline tracker
  treats every track on its own).
- ``readout``: the trained R6 / R2 refiners read out by FlowDec alone (the paper) or polished by
  Lucas-Kanade against X_{j-1} (``R6-lk-prev``), X0 (``R6-lk-ref``), first X_{j-1} then X0
  (``R6-lk-seq``) or both jointly (``R6-lk``, ``R2-lk``; what ``Tracker.pretrained()`` runs); no
  training of their own.
- ``baselines``: OpenCV KLT with VINS-Mono's settings (``KLT``), with its forward-backward check
  (``KLT-FB``), OpenCV DIS dense flow sampled at the features (``DIS``), beside R1 and R6.

Presets (:func:`make_experiment`): ``smoke`` (minutes: generates a tiny dataset itself, random
CoarseFlowNet, 2 refiner steps per row; what CI runs), ``cpu`` (a few hours on a 2-core machine:
the shipped 640x480 data and a trained CoarseFlowNet, 400 refiner steps per row) and ``paper``
(paper-scale training for a GPU).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path
from typing import Literal

from kltnet_jax.tracker import TrackerConfig
from kltnet_jax.train import LoopConfig, OptimConfig
from kltnet_jax.train.refiner import RefinerTrainConfig

Method = Literal["kltnet", "coarse", "klt", "klt_fb", "dis"]
LK = {"lk_iterations": 5}
"""LK iterations of the readout rows (as ``kltnet_jax.pretrained.LK_READOUT``)."""


Preset = Literal["smoke", "cpu", "paper"]


@dataclasses.dataclass(frozen=True)
class Row:
    """One table row: how its tracks are made and which of them the estimator proxy sees."""

    name: str
    """Short id used in tables, file names and ``--only`` (e.g. ``R6``)."""
    label: str
    """What the row is, for the tables."""
    method: Method
    """``kltnet``: CoarseFlowNet + a refiner trained with ``train``; ``coarse``: CoarseFlowNet only;
    ``klt``/``klt_fb``: OpenCV KLT without/with the forward-backward check; ``dis``: OpenCV DIS."""
    train: RefinerTrainConfig | None = None
    """Refiner training of a ``kltnet`` row (``data`` and ``workdir`` are set by the runner)."""
    max_tracks: int | None = None
    """Estimator proxy from only the first this many evaluated tracks of each sequence (None: all)."""
    readout: tuple[tuple[str, object], ...] = ()
    """Readout overrides applied to the trained refiner at evaluation only (``RefinerConfig.lk_*``,
    ``kltnet_jax.pretrained.READOUT_FIELDS``): they own no parameters, so such a row shares the
    training of the row it modifies and differs from it only in how offsets are read out."""


@dataclasses.dataclass(frozen=True)
class GenerateConfig:
    """A tiny dataset the smoke preset renders itself (data_gen ``debug`` / ``eval`` presets,
    overridden to stay small).  Eval uses data_gen's ``eval`` preset: its own seed salt and the
    held-out texture pool, so no training seed or texture is ever evaluated on."""

    train_sequences: int = 2
    """Training sequences (data_gen ``debug`` preset, 160x120)."""
    train_frames: int = 8
    """Frames per training sequence."""
    eval_sequences: int = 1
    """Held-out evaluation sequences (data_gen ``eval`` preset)."""
    eval_frames: int = 10
    """Frames per evaluation sequence (>= 6: the temporal metrics need five scored intervals)."""
    width: int = 160
    """Image width of both splits."""
    height: int = 120
    """Image height of both splits."""
    eval_seed: int = 1
    """Base seed of the eval split; seed 1 keeps ~20 tracks visible through all 10 frames at 160x120
    with the smooth camera below (seed 0 loses every track by frame 7)."""
    eval_speed: tuple[float, float] = (0.03, 0.06)
    """Camera speed range of the eval split (m/frame; the debug preset's, slower than eval's)."""
    min_distance: float = 8.0
    """GFTT minimum distance (px): VINS-Mono's 30 px leaves almost no feature at 160x120."""
    min_parallax_deg: float = 0.2
    """Tracks with less parallax are dropped (degrees; 8 frames at 160x120 have little)."""


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """Held-out evaluation: which data, the tracker's settings, and the estimator proxy's."""

    sequences: int | None = None
    """Evaluate on the first this many sequences of the eval data (None: all)."""
    frames: int | None = None
    """Use the first this many frames of each sequence (None: the shortest sequence's length).
    All sequences are cut to one length so that their time intervals line up."""
    tracker: TrackerConfig = TrackerConfig()
    """KLTNet's tracker settings (``min_scale`` drops observations of low normalised scale)."""
    reject_scale: float = 0.25
    """Estimator proxy: observations whose trace(W) is below this fraction of the sequence's median
    are dropped in the ``*_rej`` variants (see ``kltnet_jax.eval.proxy``)."""
    min_points: int = 6
    """Estimator proxy: fewest observations a frame needs for PnP to be scored."""
    n_intervals: int = 5
    """Temporal intervals (the paper's 0-40 ... 160-200 for 200 frames)."""


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    """A resolved ablation run: what ``config.json`` in the run directory records."""

    preset: Preset
    """Which preset this was made from."""
    train_data: Path
    """data_gen training dataset (for the smoke preset: generated under the run directory)."""
    eval_data: Path
    """Held-out data_gen evaluation dataset."""
    flow_weights: Path | None
    """Frozen CoarseFlowNet weights; None: a randomly initialised one (smoke only), saved under the
    run directory."""
    base: RefinerTrainConfig
    """R6, the paper's KLTNet: every ``kltnet`` row is a ``dataclasses.replace`` of it."""
    eval: EvalConfig = EvalConfig()
    """Evaluation settings shared by every row."""
    generate: GenerateConfig | None = None
    """Render the train/eval data first (smoke); None: they must exist."""
    rows: tuple[str, ...] = ()
    """Rows run by default (``--only`` picks a subset of all rows instead)."""


def make_rows(base: RefinerTrainConfig) -> dict[str, Row]:
    """Every row, in table order; the ``kltnet`` rows differ from ``base`` only where named."""
    r = dataclasses.replace
    kl = lambda name, label, **kw: Row(name, label, "kltnet", r(base, **kw))  # noqa: E731
    rows = [
        Row("R1", "CoarseFlowNet only, W = I", "coarse"),
        kl("R2", "+ refiner, W = I (fixed)", strategy="fixed"),
        kl("R3", "isotropic W, reprojection NLL", strategy="nll_iso"),
        kl("R4", "anisotropic W, reprojection NLL", strategy="nll_aniso"),
        kl("R3-nll0.005", "R3 with lambda_nll 0.005", strategy="nll_iso", lambda_nll=0.005),
        kl("R4-nll0.005", "R4 with lambda_nll 0.005", strategy="nll_aniso", lambda_nll=0.005),
        kl("R5", "isotropic W, triangulation", strategy="tri_iso"),
        kl("R6", "anisotropic W, triangulation (KLTNet)", strategy="tri_aniso"),
        kl("P-two", "two patches (no X0), as R6", refiner=r(base.refiner, patches="two")),
        kl("S-implicit", "implicit adjoint, as R6", adjoint="implicit"),
        kl("S-gn1", "1 Gauss-Newton update, as R6", tri_iterations=1),
        kl("S-gn5", "5 Gauss-Newton updates, as R6", tri_iterations=5),
        kl("S-damp0.01", "damping 0.01, as R6", damping=0.01),
        kl("S-damp1", "damping 1, as R6", damping=1.0),
        *[
            dataclasses.replace(kl(f"N{n}", f"R6, first {n} tracks", strategy="tri_aniso"), max_tracks=n)
            for n in (150, 100, 50, 25)
        ],
        *[
            dataclasses.replace(
                kl(name, label, strategy=strategy), readout=tuple(LK.items()) + (("lk_template", template),)
            )
            for name, label, strategy, template in (
                ("R6-lk", "R6 + LK readout (X_{j-1} and X0 jointly)", "tri_aniso", "joint"),
                ("R6-lk-prev", "R6 + LK readout against X_{j-1}", "tri_aniso", "previous"),
                ("R6-lk-ref", "R6 + LK readout against X0", "tri_aniso", "reference"),
                ("R6-lk-seq", "R6 + LK readout, X_{j-1} then X0", "tri_aniso", "previous+reference"),
                ("R2-lk", "R2 + LK readout (X_{j-1} and X0 jointly)", "fixed", "joint"),
            )
        ],
        # W from the LK estimate's own information (RefinerConfig.lk_weights="hessian"), with the
        # gain calibrated for the row's weights, read from their sidecar by the runner
        # (kltnet_jax.pretrained.hessian_gain; python -m experiments.calibrate_lk_weights --write).
        *[
            dataclasses.replace(
                kl(name, label, strategy=strategy),
                readout=tuple(LK.items()) + (("lk_template", "joint"), ("lk_weights", "hessian")),
            )
            for name, label, strategy in (
                ("R6-lkH", "R6 + LK readout, W from the LK Hessian", "tri_aniso"),
                ("R2-lkH", "R2 + LK readout, W from the LK Hessian", "fixed"),
            )
        ],
        # The same W with the learned scale for the drop test (lk_scale="learned"): the tracks of
        # R6-lk / R2-lk exactly, so these rows differ from those only in W.
        *[
            dataclasses.replace(
                kl(name, label, strategy=strategy),
                readout=tuple(LK.items())
                + (("lk_template", "joint"), ("lk_weights", "hessian"), ("lk_scale", "learned")),
            )
            for name, label, strategy in (
                ("R6-lkW", "R6 + LK readout, W from the LK Hessian, R6-lk's tracks", "tri_aniso"),
                ("R2-lkW", "R2 + LK readout, W from the LK Hessian, R2-lk's tracks", "fixed"),
            )
        ],
        Row("KLT", "OpenCV KLT (VINS-Mono settings)", "klt"),
        Row("KLT-FB", "OpenCV KLT + forward-backward check", "klt_fb"),
        Row("DIS", "OpenCV DIS dense flow at the features", "dis"),
    ]
    return {row.name: row for row in rows}


ROW_NAMES = tuple(make_rows(RefinerTrainConfig()))

TABLES: dict[str, tuple[str, ...]] = {
    "main": ("R1", "R2", "R3", "R4", "R5", "R6"),
    "patches": ("P-two", "R6"),
    "solver": ("R6", "S-implicit", "S-gn1", "S-gn5", "S-damp0.01", "S-damp1"),
    "tracks": ("R6", "N150", "N100", "N50", "N25"),
    "nll": ("R3", "R4", "R3-nll0.005", "R4-nll0.005", "R6"),
    "baselines": ("KLT", "KLT-FB", "DIS", "R1", "R6"),
    "readout": ("R6", "R6-lk-prev", "R6-lk-ref", "R6-lk-seq", "R6-lk", "R2", "R2-lk", "KLT"),
    "weights_lk": ("R6-lk", "R6-lkH", "R6-lkW", "R2-lk", "R2-lkH", "R2-lkW", "KLT"),
}
"""Tables and their rows; a row may appear in several (R6 is every ablation's reference)."""


def _base(preset: Preset) -> RefinerTrainConfig:
    if preset == "smoke":
        return RefinerTrainConfig(
            seq_len=8,
            tracks_per_sequence=8,
            sequences_per_step=1,
            min_parallax_deg=0.2,
            median_sequences=2,
            optim=OptimConfig(total_steps=2, lr=1e-4, warmup_steps=0),
            loop=LoopConfig(checkpoint_every=2, log_every=1, progress=False),
        )
    if preset == "cpu":
        return RefinerTrainConfig(
            seq_len=24,
            tracks_per_sequence=32,
            sequences_per_step=2,
            optim=OptimConfig(total_steps=400, lr=5e-4, warmup_steps=40),
            loop=LoopConfig(checkpoint_every=50, log_every=10, progress=False),
        )
    if preset == "paper":
        return RefinerTrainConfig(
            seq_len=24,
            tracks_per_sequence=64,
            sequences_per_step=8,
            optim=OptimConfig(total_steps=20000, lr=5e-4, warmup_steps=500),
            loop=LoopConfig(checkpoint_every=500, log_every=50, progress=False),
        )
    raise ValueError(f"unknown preset {preset!r}")


def make_experiment(
    preset: Preset,
    out: Path,
    *,
    train_data: Path | None = None,
    eval_data: Path | None = None,
    flow_weights: Path | None = None,
) -> ExperimentConfig:
    """The resolved config of a preset.  ``smoke`` renders its own data under ``out/data`` and
    uses a random CoarseFlowNet unless paths are given; ``cpu`` and ``paper`` need all three."""
    out = Path(out).absolute()
    if preset == "smoke":
        if (train_data is None) != (eval_data is None):
            raise ValueError(
                "preset 'smoke' takes both --train-data and --eval-data, or neither (then it renders both)"
            )
        return ExperimentConfig(
            preset="smoke",
            train_data=Path(train_data).absolute() if train_data else out / "data" / "train",
            eval_data=Path(eval_data).absolute() if eval_data else out / "data" / "eval",
            flow_weights=Path(flow_weights).absolute() if flow_weights else None,
            base=_base("smoke"),
            generate=None if (train_data or eval_data) else GenerateConfig(),
            rows=("R1", "R2", "R3", "R4", "R5", "R6", "KLT"),
        )
    missing = [
        n
        for n, v in (("--train-data", train_data), ("--eval-data", eval_data), ("--flow-weights", flow_weights))
        if v is None
    ]
    if missing:
        raise ValueError(f"preset {preset!r} needs {', '.join(missing)}")
    return ExperimentConfig(
        preset=preset,
        train_data=Path(train_data).absolute(),
        eval_data=Path(eval_data).absolute(),
        flow_weights=Path(flow_weights).absolute(),
        base=_base(preset),
        rows=ROW_NAMES,
    )


def to_json(obj) -> object:
    """A dataclass (or anything JSON can hold after ``str`` of Paths) as plain JSON data."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        obj = dataclasses.asdict(obj)
    return json.loads(json.dumps(obj, default=str))


def config_hash(obj) -> str:
    """Short stable hash of a config's JSON form (keys a training workdir and a row's results)."""
    return hashlib.sha256(json.dumps(to_json(obj), sort_keys=True).encode()).hexdigest()[:12]
