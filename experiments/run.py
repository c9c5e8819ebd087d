"""The ablation runner: ``python -m experiments.run --preset smoke|cpu|paper --out runs/ablation``.

Layout of a run directory::

    <out>/config.json              resolved ExperimentConfig (a rerun with another one fails)
    <out>/rows/<row>.json          per-row metrics (a finished row is skipped on rerun)
    <out>/rows/<row>_errors.npy    its (T-1, P) tracking errors (inf = lost), for the box plots
    <out>/tables.md, <table>.csv   main / patches / solver / tracks / baselines tables
    <out>/figures/*.png            precision curve, temporal box plot, estimator-proxy bars
    <out>/train/<strategy>-<hash>/ refiner training runs (train_refiner's checkpoints: resumed)
    <out>/flow/                    the random CoarseFlowNet of the smoke preset
    <out>/cache/                   CoarseFlowNet flows of the train and eval sequences
    <out>/data/                    the smoke preset's generated train / held-out eval data

Rows that train the same refiner share one training run (R6 is also P-triplet, the solver
reference and the source of the N* rows).  See ``experiments/README.md`` for wall times.

Expected (``--preset cpu`` on 8 ``eval`` sequences x 200 frames, the shipped 20,000-step
CoarseFlowNet, 2-core CPU, ``experiments/results/flow20k_2026-12-15/``): within 1 px OpenCV KLT
53.5%, R1 4.3%, R2 45.7%, R6 48.8% (the paper's readout; with the shipped LK readout R6 80.1%,
``experiments/results/readout_2026-12-16/``).
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
import traceback
from pathlib import Path

import numpy as np

from kltnet_jax.io import NO_DEFAULT, config_differences, field_defaults
from kltnet_jax.train import ConfigMismatchError

from .configs import ExperimentConfig, Preset, Row, config_hash, make_experiment, make_rows, to_json


class RowsFailedError(RuntimeError):
    """Some rows failed; every other row ran and the tables and figures were written."""


def _log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def _check_config(out: Path, cfg: ExperimentConfig) -> None:
    path = out / "config.json"
    record = to_json(cfg)
    if path.exists():
        old = json.loads(path.read_text())
        # The default row selection may grow between versions; everything else defines the run,
        # except a field added to the code since, while it keeps its default (the old behaviour).
        defaults = field_defaults(cfg)
        diffs = [
            d
            for k in sorted(set(old) | set(record))
            if k != "rows"
            for d in config_differences(old.get(k), record.get(k), defaults.get(k, NO_DEFAULT), k)
        ]
        if diffs:
            raise ConfigMismatchError(
                f"{path} records a different {', '.join(sorted({d.split('.')[0].split(':')[0] for d in diffs}))}; "
                f"use a new --out ({'; '.join(diffs)})"
            )
    _atomic_write(path, json.dumps(record, indent=2, sort_keys=True) + "\n")


def generate_data(cfg: ExperimentConfig) -> None:
    """Render the smoke preset's train and held-out eval data (resumes; skips finished sequences)."""
    import data_gen as dg

    g = cfg.generate
    tracks = lambda c: dataclasses.replace(c.tracks, min_distance=g.min_distance, min_parallax=g.min_parallax_deg)  # noqa: E731
    train = dg.preset("debug", sequences=g.train_sequences, frames=g.train_frames, width=g.width, height=g.height)
    dg.write_dataset(cfg.train_data, dataclasses.replace(train, tracks=tracks(train)), "debug")
    ev = dg.preset(
        "eval", sequences=g.eval_sequences, frames=g.eval_frames, width=g.width, height=g.height, seed=g.eval_seed
    )
    # The eval preset (held-out textures and seed salt) with a smooth, slow camera: at 160x120 its
    # rotation bursts leave no track visible through the sequence.
    cam = dataclasses.replace(ev.sequence.camera, motions=("smooth",), speed=g.eval_speed)
    ev = dataclasses.replace(ev, sequence=dataclasses.replace(ev.sequence, camera=cam), tracks=tracks(ev))
    dg.write_dataset(cfg.eval_data, ev, "eval")


def load_flow(cfg: ExperimentConfig, out: Path):
    """The frozen CoarseFlowNet and the SHA-256 of its weights (recorded beside every refiner
    trained on it; its first 16 hex digits name the flow caches)."""
    from kltnet_jax.pretrained import FlowPredictor
    from kltnet_jax.train import read_params_metadata, save_params

    path = cfg.flow_weights
    if path is None:
        import jax

        from kltnet_jax.models import CoarseFlowConfig, init_coarse_flow

        path = out / "flow" / "coarse_flow_random.msgpack"
        if not path.exists():
            model, params = init_coarse_flow(jax.random.key(0), CoarseFlowConfig(), (64, 64))
            save_params(
                path,
                params,
                {
                    "kind": "coarse_flow",
                    "model_config": dataclasses.asdict(model.config),
                    "note": "random init (smoke)",
                },
            )
    return FlowPredictor.load(path), read_params_metadata(path)["sha256"]


SEEDED_RECORD = "seeded_from.json"
"""Marks a training directory whose weights were placed there rather than trained by its row."""


def training_dir(out: Path, row: Row, train_data: Path) -> Path:
    """Where the runner keeps ``row``'s training under run directory ``out`` (keyed by its config,
    with ``train_data`` the path given as ``--train-data``)."""
    tcfg = dataclasses.replace(row.train, data=train_data, workdir=Path("."))
    return Path(out) / "train" / f"{tcfg.strategy}-{config_hash(tcfg)}"


def train_row(row: Row, cfg: ExperimentConfig, out: Path, flow, flow_sha: str):
    """Train (or resume, or reuse) the refiner of a kltnet row; returns ``(model, params, median_scale)``."""
    from kltnet_jax.pretrained import load_refiner
    from kltnet_jax.train.refiner import train_refiner

    wd = training_dir(out, row, cfg.train_data)
    tcfg = dataclasses.replace(row.train, data=cfg.train_data, workdir=wd)
    weights = wd / "refiner.msgpack"
    done = False
    if weights.exists():
        from kltnet_jax.train import read_params_metadata

        done = read_params_metadata(weights).get("steps") == tcfg.optim.total_steps
        # Weights put here by ``experiments.seed_from_shipped --r6/--r2`` (another run's export):
        # evaluated as they are; the tables report their own step count.
        seeded = wd / SEEDED_RECORD
        if not done and seeded.exists():
            _log(f"{row.name}: evaluating seeded weights ({json.loads(seeded.read_text())['source']})")
            done = True
    if not done:
        wd.mkdir(parents=True, exist_ok=True)
        # One flow cache for all rows: train_refiner keeps its own under workdir/flow_cache/<flow_id>.
        shared = out / "cache" / "train_flow"
        shared.mkdir(parents=True, exist_ok=True)
        link = wd / "flow_cache"
        if not link.exists() and not link.is_symlink():
            link.symlink_to(shared.absolute(), target_is_directory=True)
        _log(f"{row.name}: training {wd.name} ({tcfg.optim.total_steps} steps)")
        train_refiner(tcfg, flow_fn=flow.pair_flow, flow_id=flow_sha[:16], flow_sha256=flow_sha)
    model, params, meta = load_refiner(weights)
    return model, params, float(meta.get("median_scale", 1.0)), meta


def readout_fields(row: Row, meta: dict, weights: Path) -> dict:
    """The RefinerConfig fields of ``row.readout``; a Hessian-W readout without a gain takes the
    one calibrated for the row's weights (their sidecar ``meta``; an error naming the command
    that measures it when there is none)."""
    from kltnet_jax.pretrained import hessian_gain

    fields = dict(row.readout)
    if fields.get("lk_weights") == "hessian" and "lk_weight_gain" not in fields:
        fields["lk_weight_gain"] = hessian_gain(meta, weights)
    return fields


def run_row(row: Row, cfg: ExperimentConfig, out: Path, seqs, flow, flow_sha: str, flows) -> dict:
    from .evaluate import evaluate, track_sequence

    t0 = time.time()
    train_info = None
    refiner = None
    if row.method == "kltnet":
        model, params, med, meta = train_row(row, cfg, out, flow, flow_sha)
        if row.readout:
            model = type(model)(
                dataclasses.replace(
                    model.config,
                    **readout_fields(row, meta, training_dir(out, row, cfg.train_data) / "refiner.msgpack"),
                )
            )
        refiner = (model, params, med)
        train_info = {
            "median_scale": med,
            "train_wall_time_s": meta.get("train_wall_time_s"),
            "steps": meta.get("steps"),
        }
    t1 = time.time()
    results = [track_sequence(row, s, flow=flow, flows=flows, refiner=refiner, tracker=cfg.eval.tracker) for s in seqs]
    t2 = time.time()
    m, errors = evaluate(row, seqs, results, cfg.eval)
    record = {
        "row": row.name,
        "label": row.label,
        "method": row.method,
        "config_hash": config_hash(row),
        "row_config": to_json(row),
        "train": train_info,
        "eval_sequences": [s.name for s in seqs],
        "eval_frames": int(len(seqs[0].frames)),
        **m,
        "wall_time_s": {"train": t1 - t0, "track": t2 - t1, "metrics": time.time() - t2},
    }
    np.save(out / "rows" / f"{row.name}_errors.npy", errors)
    _atomic_write(out / "rows" / f"{row.name}.json", json.dumps(record, indent=1) + "\n")
    return record


def load_results(out: Path, rows: dict[str, Row]) -> tuple[dict[str, dict], dict[str, np.ndarray]]:
    """Finished rows of the run directory whose config still matches (others are stale)."""
    results, errors = {}, {}
    for name, row in rows.items():
        path = out / "rows" / f"{name}.json"
        epath = out / "rows" / f"{name}_errors.npy"
        if not (path.exists() and epath.exists()):
            continue
        try:
            r = json.loads(path.read_text())
        except json.JSONDecodeError:
            continue
        if r.get("config_hash") == config_hash(row):
            results[name], errors[name] = r, np.load(epath)
    return results, errors


def run_experiment(cfg: ExperimentConfig, out: Path, only: tuple[str, ...] | None = None) -> dict[str, dict]:
    """Run the selected rows (``only`` or ``cfg.rows``) into ``out``, skipping finished ones, then
    write the tables and figures of every finished row.  Returns the per-row results."""
    from kltnet_jax.tracker import to_gray  # noqa: F401  (imports jax before the timers start)

    from .evaluate import EvalFlows, load_eval_sequences
    from .report import write_figures, write_tables

    out = Path(out).absolute()
    out.mkdir(parents=True, exist_ok=True)
    (out / "rows").mkdir(exist_ok=True)
    _check_config(out, cfg)
    rows = make_rows(cfg.base)
    selected = tuple(only) if only else cfg.rows
    unknown = [n for n in selected if n not in rows]
    if unknown:
        raise ValueError(f"unknown rows {unknown}; choose from {list(rows)}")
    done, _ = load_results(out, rows)
    todo = [n for n in selected if n not in done]
    failed: list[str] = []
    _log(f"{len(selected) - len(todo)} of {len(selected)} rows already done; running {todo}")
    if todo:
        if cfg.generate is not None:
            generate_data(cfg)
        flow, flow_sha = load_flow(cfg, out)
        seqs = load_eval_sequences(cfg.eval_data, cfg.eval)
        flows = EvalFlows(flow, flow_sha[:16], out / "cache" / "eval_flow")
        for n in todo:
            t = time.time()
            err_path = out / "rows" / f"{n}.error.txt"
            try:
                r = run_row(rows[n], cfg, out, seqs, flow, flow_sha, flows)
            except Exception as e:  # noqa: BLE001
                # One failed row (e.g. a diverged training) must not cost the others; it is
                # recorded, reported, and retried on the next run.
                _log(f"{n}: FAILED ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}); see {err_path}")
                _atomic_write(err_path, "".join(traceback.format_exception(e)))
                failed.append(n)
                continue
            err_path.unlink(missing_ok=True)
            tr = r["tracking"]
            _log(
                f"{n}: prec@1px {tr['prec@1px']:.3f}, median long {tr.get('median_last', float('nan')):.3f} "
                f"px, {time.time() - t:.0f} s"
            )
    results, errors = load_results(out, rows)
    write_tables(out, results)
    write_figures(out, results, errors)
    if failed:
        raise RowsFailedError(
            f"rows {failed} failed (tracebacks in {out / 'rows'}/<row>.error.txt); the others are reported"
        )
    return results


@dataclasses.dataclass(frozen=True)
class Args:
    """Run the paper's ablations (R1-R6, reference patch, solver, number of tracks, baselines)."""

    preset: Preset = "smoke"
    """``smoke``: minutes, renders its own tiny data (CI); ``cpu``: a few hours on 2 cores;
    ``paper``: paper-scale training, for a GPU."""
    out: Path = Path("runs/ablation")
    """Run directory (resumed when it exists)."""
    only: str | None = None
    """Comma-separated rows to run instead of the preset's (e.g. ``R1,R6,KLT``); all rows:
    ``R1 R2 R3 R4 R3-nll0.005 R4-nll0.005 R5 R6 P-two S-implicit S-gn1 S-gn5 S-damp0.01 S-damp1
    N150 N100 N50 N25 R6-lk R6-lk-prev R6-lk-ref R6-lk-seq R2-lk KLT KLT-FB DIS``."""
    train_data: Path | None = None
    """data_gen training dataset (required by cpu/paper; smoke renders its own)."""
    eval_data: Path | None = None
    """Held-out data_gen eval dataset, ``python -m data_gen --preset eval`` (required by cpu/paper)."""
    flow_weights: Path | None = None
    """Trained CoarseFlowNet weights (required by cpu/paper; smoke uses a random one)."""
    eval_sequences: int | None = None
    """Evaluate on only the first this many eval sequences (None: the preset's choice, all)."""


def main(argv: list[str] | None = None) -> int:
    import tyro

    args = tyro.cli(Args, args=argv)
    cfg = make_experiment(
        args.preset, args.out, train_data=args.train_data, eval_data=args.eval_data, flow_weights=args.flow_weights
    )
    if args.eval_sequences is not None:
        cfg = dataclasses.replace(cfg, eval=dataclasses.replace(cfg.eval, sequences=args.eval_sequences))
    only = tuple(s.strip() for s in args.only.split(",") if s.strip()) if args.only else None
    t = time.time()
    try:
        results = run_experiment(cfg, args.out, only)
    except RowsFailedError as e:
        _log(str(e))
        return 1
    _log(f"{len(results)} rows reported in {args.out.absolute()} ({time.time() - t:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
