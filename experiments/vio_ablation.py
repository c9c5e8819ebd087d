"""ATE for the tracking rows of the ablation: each front end once per sequence, the GTSAM back end
once per IMU noise seed on the same tracks (``kltnet vio --imu-noise-seeds``), mean and spread.

    python -m experiments.vio_ablation --out runs/vio_ablation --data data/vio/seq_00000 data/vio_fast/seq_00000 \\
        data/vio_lowtex/seq_00000 [--seeds 0 1 2] [--only KLT,R6-lk]

Rows (front ends; every KLTNet row uses the shipped CoarseFlowNet):

- ``KLT``: OpenCV pyramidal LK with VINS-Mono's loop (150 features, W = I);
- ``R1``: CoarseFlowNet alone (W = I);
- ``R2`` / ``R2-lk``: the refiner trained with W = I (offset loss), paper readout / LK readout;
- ``R6`` / ``R6-lk``: the paper's KLTNet (anisotropic W, triangulation loss), paper / LK readout
  (``R6-lk`` is what ``Tracker.pretrained()`` runs);
- ``R6mix`` / ``R6mix-lk``: R6 from the stage-2 campaign (``refiner_mix[_paper]``: 8,000 steps
  on ``train_mix``, ``experiments/campaigns/r6_mix``), paper / LK readout; ``R6mix-lkH``: its LK
  readout with the Hessian W (``refiner_mix_hessian``), ``R6mix-lkW`` the same W with the learned
  scale for the drop test (``refiner_mix_hessian_w``: the tracks of ``R6mix-lk``);
- ``R6-lkH`` / ``R2-lkH``: the LK readout of those weights with W from the LK estimate's own
  information (``RefinerConfig.lk_weights="hessian"``) instead of the learned W / W = I;
  the tracker's drop test then reads the Hessian's scale too, so their tracks differ;
- ``R6-lkW`` / ``R2-lkW``: the same Hessian W with the learned scale for the drop test
  (``lk_scale="learned"``): exactly the tracks of ``R6-lk`` / ``R2-lk``, only W differs;
- ``N100`` / ``N50`` / ``N25`` (the paper's R7-R9): ``R6-lk`` with at most 100 / 50 / 25 features.

``R3`` / ``R4`` / ``R5`` / ``P-two`` (isotropic / anisotropic W with the reprojection NLL,
isotropic W with the triangulation loss, R6 without the reference patch) have no shipped weights:
with ``--runner-out DIR --runner-train-data PATH`` they are the refiners that
``experiments.run --preset cpu --out DIR --train-data PATH`` trained for those rows, paper readout
(like ``R2`` / ``R6``); or, with ``--runner-weights DIR``, the exported files ``DIR/<row>.msgpack``
(``experiments/results/runner_rows_2026-12-17/weights/`` holds the ones of the committed table).  Resumable: a
(sequence, row) whose ``metrics.json`` records the same seeds and back-end settings is skipped
(``--lambda-initial``: the back end's initial damping, ``VioConfig.lambda_initial``).  A sequence
``DATASET/seq_NNNNN`` is labelled ``DATASET``, or ``DATASET_NNNNN`` where several of one dataset
are given (``sequence_labels``); its results live in ``--out/<label>/<row>/``.  A sequence with a
recorded IMU (real data, or semi-real from ``python -m data_gen --trajectory``) runs once, with
that IMU (spread 0).  Writes
``vio_ablation.json`` and ``vio_ablation.md`` in ``--out``.

Expected (``python -m data_gen --out data/<p> --preset <p> --sequences 3 --seed 0 --format euroc``
for ``vio``, ``vio_fast``, ``vio_lowtex``, seeds 0 1 2; library of 2026-12-24, ``docs/RESULTS.md``,
"Real data"): mean ATE SE(3) over the nine sequences ``R6-lk`` 2.65 cm, ``KLT`` 80.5 cm (KLT
diverges on ``vio_lowtex`` 2; 2.63 cm over the other eight). Semi-real V1_02 (``--trajectory``,
one run on the recorded IMU): ``R6-lk`` 3.69 cm, ``KLT`` 4.54 cm.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from kltnet_jax.io import config_differences, field_defaults, jsonable
from kltnet_jax.vio import VioConfig

ROWS: dict[str, dict] = {
    "KLT": dict(tracker="klt"),
    "R1": dict(refiner="coarse"),
    "R2": dict(refiner="refiner_fixed_paper"),
    "R2-lk": dict(refiner="refiner_fixed"),
    "R6": dict(refiner="refiner_paper"),
    "R6-lk": dict(refiner="refiner"),
    "R6mix": dict(refiner="refiner_mix_paper"),
    "R6mix-lk": dict(refiner="refiner_mix"),
    "R6mix-lkH": dict(refiner="refiner_mix_hessian"),
    "R6mix-lkW": dict(refiner="refiner_mix_hessian_w"),
    "R6-lkH": dict(refiner="refiner_hessian"),
    "R2-lkH": dict(refiner="refiner_fixed_hessian"),
    "R6-lkW": dict(refiner="refiner_hessian_w"),
    "R2-lkW": dict(refiner="refiner_fixed_hessian_w"),
    "N100": dict(refiner="refiner", max_features=100),
    "N50": dict(refiner="refiner", max_features=50),
    "N25": dict(refiner="refiner", max_features=25),
}
"""Row name -> front end and observation settings (the options of ``kltnet vio``: ``tracker``,
``refiner``, ``max_features``, ``min_distance``, ``sigma_px``)."""
RUNNER_ROWS = ("R3", "R4", "R5", "P-two")
"""Rows whose weights come from a runner directory (``--runner-out``)."""


def runner_rows(runner_out: Path, train_data: Path) -> dict[str, dict]:
    """Row settings for :data:`RUNNER_ROWS`: the refiner each trained in ``runner_out``;
    raises ``FileNotFoundError`` naming the row whose training has not finished there."""
    from experiments import configs
    from experiments.run import training_dir
    from kltnet_jax.io import read_params_metadata
    from kltnet_jax.pretrained import SHIPPED

    cfg = configs.make_experiment(
        "cpu", runner_out, train_data=train_data, eval_data=Path("unused"), flow_weights=SHIPPED["coarse_flow"]
    )
    rows = configs.make_rows(cfg.base)
    out = {}
    for name in RUNNER_ROWS:
        w = training_dir(Path(runner_out), rows[name], cfg.train_data) / "refiner.msgpack"
        if not w.is_file() or read_params_metadata(w).get("steps") != rows[name].train.optim.total_steps:
            raise FileNotFoundError(f"{name}: no finished training at {w} (run experiments.run --only {name} first)")
        out[name] = dict(refiner=str(w))
    return out


def runner_weight_files(folder: Path) -> dict[str, dict]:
    """Row settings for :data:`RUNNER_ROWS` from exported refiners ``folder/<row>.msgpack``
    (each with its JSON sidecar); raises ``FileNotFoundError`` naming the first row without them."""
    from kltnet_jax.io import metadata_path

    out = {}
    for name in RUNNER_ROWS:
        w = Path(folder) / f"{name}.msgpack"
        for f in (w, metadata_path(w)):
            if not f.is_file():
                raise FileNotFoundError(f"{name}: no exported refiner at {w} ({f.name} is missing)")
        out[name] = dict(refiner=str(w))
    return out


_METRICS = (
    ("keyframes/ate_se3_rmse_m", "ATE SE(3) cm"),
    ("keyframes/ate_4dof_rmse_m", "ATE 4-DoF cm"),
    ("keyframes/rpe_trans_rmse_m", "RPE 1 s cm"),
)


def run_row(
    seq: Path, row: str, seeds: tuple[int, ...], out: Path, vio: VioConfig = VioConfig(), overrides: dict | None = None
) -> dict:
    """``kltnet vio`` for one row on one sequence over ``seeds``, or its stored summary when that
    was made with the same seeds and back-end settings (fields added to ``VioConfig`` since then
    count as the same while they keep their defaults)."""
    if real_imu(seq):
        seeds = ()  # the recorded IMU, once: there is no motion model to redraw its noise on
    path = out / "metrics.json"
    if path.exists():
        m = json.loads(path.read_text())
        if "sequence" in m and Path(m["sequence"]).resolve() != Path(seq).resolve():
            raise ValueError(f"{out} holds the results of {m['sequence']}, not of {seq}: give another --out")
        stored = m.get("args", {}).get("vio", {})
        if "stats" not in m and not seeds:
            m = _one_run_summary(m)
        if m.get("imu_noise_seeds") == list(seeds) and not config_differences(
            stored, jsonable(vio), field_defaults(vio)
        ):
            return m
    m = _run(seq, out, seeds, vio, ROWS[row] if overrides is None else overrides)
    return m if seeds else _one_run_summary(m)


ROW_DEFAULTS = {"tracker": "kltnet", "refiner": "refiner", "max_features": 150, "min_distance": 30, "sigma_px": 1.5}
"""The settings a row does not override (``kltnet vio``'s defaults)."""


def _run(seq: Path, out: Path, seeds: tuple[int, ...], vio_config: VioConfig, settings: dict) -> dict:
    """One row on one sequence through the library (``kltnet_jax.vio.run_sequence``); writes what
    ``kltnet vio`` writes into ``out`` and returns its metrics."""
    from data_gen import resimulate_imu
    from data_gen.euroc import read_euroc
    from kltnet_jax import vio
    from kltnet_jax.frontends import make_frontend

    unknown = set(settings) - set(ROW_DEFAULTS)
    if unknown:
        raise ValueError(f"unknown row settings {sorted(unknown)}; known: {sorted(ROW_DEFAULTS)}")
    o = {**ROW_DEFAULTS, **settings}
    sequence = read_euroc(seq)
    imus = None
    if seeds:
        imus = [vio.ImuInput.from_simulation(resimulate_imu(seq, k), k) for k in seeds]
    frontend = make_frontend(o["tracker"], o["refiner"], o["max_features"], o["min_distance"])
    config = vio.SequenceRunConfig(vio=vio_config, sigma_px=o["sigma_px"], frontend_weights=o["tracker"] != "klt")
    label = "klt" if o["tracker"] == "klt" else f"kltnet:{o['refiner']}"
    run = vio.run_sequence(sequence, frontend, config, imus=imus, label=label)
    args = {"sequence": str(seq), "imu_noise_seeds": list(seeds), **o, "vio": jsonable(vio_config)}
    return vio.write_sequence_run(out, sequence, run, {"sequence": str(seq), "args": args}, title=Path(seq).name)


def real_imu(seq: Path) -> bool:
    """Whether a sequence's IMU was recorded (a real sequence, or a semi-real one of ``python -m
    data_gen --trajectory``), so it runs once with that IMU instead of once per noise seed."""
    rec = Path(seq) / "sequence.json"
    if not rec.is_file():
        return True
    return bool(json.loads(rec.read_text()).get("trajectory"))


def _one_run_summary(m: dict) -> dict:
    """A single run's metrics in the shape of a seeds summary (the recorded IMU; spread 0)."""
    from kltnet_jax.vio import SUMMARISED as _SUMMARISED

    stats = {
        f"{part}/{key}": {
            "mean": m[part][key],
            "std": 0.0,
            "min": m[part][key],
            "max": m[part][key],
            "values": [m[part][key]],
        }
        for part, key in _SUMMARISED
    }
    return {
        **{
            k: m[k]
            for k in (
                "sequence",
                "tracker",
                "frames",
                "duration_s",
                "frontend_ms_per_frame",
                "backend_ms_per_frame",
                "realtime_factor",
                "realtime_factor_serial",
                "pipelined",
                "args",
            )
        },
        "imu_noise_seeds": [],
        "stats": stats,
        "failures": len(m["failures"]),
        "warnings": m.get("warnings", []),
    }


def sequence_labels(seqs: list[Path]) -> list[str]:
    """Table labels (and result folder names) of the ``--data`` sequences: a data_gen sequence
    ``DATASET/seq_NNNNN`` is ``DATASET`` when it is the only one of its dataset in the list,
    ``DATASET_NNNNN`` otherwise; any other folder is its own name.  Raises on a repeated label."""
    seqs = [Path(s) for s in seqs]
    parents = [s.parent.name if s.name.startswith("seq_") else None for s in seqs]
    labels = [
        s.name if p is None else p if parents.count(p) == 1 else f"{p}_{s.name[len('seq_') :]}"
        for s, p in zip(seqs, parents)
    ]
    if len(set(labels)) != len(labels):
        dup = sorted({x for x in labels if labels.count(x) > 1})
        raise ValueError(f"sequences with the same label {dup}: give each sequence once")
    return labels


def table(results: dict[str, dict[str, dict]]) -> str:
    """Markdown: one line per (sequence, row), mean +- sample std over the seeds, in cm."""
    head = (
        "| sequence | row | "
        + " | ".join(n for _, n in _METRICS)
        + " | front / back ms per frame | back-end retries |\n"
    )
    head += "|---|---|" + "---:|" * len(_METRICS) + "---|---:|\n"
    lines = []
    for seq, rows in results.items():
        for row, m in rows.items():
            cells = [f"{100 * m['stats'][k]['mean']:.2f} ± {100 * m['stats'][k]['std']:.2f}" for k, _ in _METRICS]
            lines.append(
                f"| {seq} | {row} | "
                + " | ".join(cells)
                + f" | {m['frontend_ms_per_frame']:.1f} / {m['backend_ms_per_frame']:.1f} | {m['failures']} |\n"
            )
    return head + "".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.vio_ablation", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument(
        "--data", type=Path, nargs="+", required=True, help="EuRoC-layout sequence folders (data_gen --format euroc)"
    )
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="IMU noise seeds (0 = the IMU on disk)")
    ap.add_argument("--only", default=",".join(ROWS), help=f"comma-separated rows of {list(ROWS)}")
    ap.add_argument(
        "--lambda-initial",
        type=float,
        default=VioConfig().lambda_initial,
        help="the back end's initial Levenberg-Marquardt damping (VioConfig.lambda_initial)",
    )
    ap.add_argument(
        "--backend",
        choices=["gtsam", "jax"],
        default=VioConfig().backend,
        help="the back end's solver (VioConfig.backend): GTSAM's fixed-lag smoother or the JAX window",
    )
    ap.add_argument(
        "--runner-out", type=Path, help=f"run directory of experiments.run --preset cpu with rows {list(RUNNER_ROWS)}"
    )
    ap.add_argument(
        "--runner-train-data", type=Path, default=Path("data/train"), help="the --train-data that run was given"
    )
    ap.add_argument(
        "--runner-weights",
        type=Path,
        help=f"instead of --runner-out: a folder of exported refiners <row>.msgpack for {list(RUNNER_ROWS)}",
    )
    a = ap.parse_args(argv)
    rows = [r.strip() for r in a.only.split(",") if r.strip()]
    known = {**ROWS, **{r: None for r in RUNNER_ROWS}}
    if unknown := sorted(set(rows) - set(known)):
        raise SystemExit(f"python -m experiments.vio_ablation: unknown rows {unknown}; choose from {list(known)}")
    table_rows = dict(ROWS)
    if wanted := [r for r in rows if r in RUNNER_ROWS]:
        if (a.runner_out is None) == (a.runner_weights is None):
            raise SystemExit(
                f"python -m experiments.vio_ablation: rows {wanted} need --runner-out or --runner-weights, "
                "one of the two (they have no shipped weights)"
            )
        try:
            table_rows.update(
                runner_weight_files(a.runner_weights)
                if a.runner_weights
                else runner_rows(a.runner_out, a.runner_train_data)
            )
        except FileNotFoundError as e:
            raise SystemExit(f"python -m experiments.vio_ablation: {e}") from None
    seeds = tuple(dict.fromkeys(a.seeds))
    vio = VioConfig(lambda_initial=a.lambda_initial, backend=a.backend)
    results: dict[str, dict[str, dict]] = {}
    names = sequence_labels(a.data)
    # Row by row over every sequence, so a stopped run has whole rows.
    for row in rows:
        for seq, name in zip(a.data, names):
            m = run_row(seq, row, seeds, a.out / name / row, vio, table_rows[row])
            results.setdefault(name, {})[row] = m
            used = m.get("imu_noise_seeds") or "the recorded IMU"
            print(
                f"{name} {row}: ATE SE(3) {100 * m['stats']['keyframes/ate_se3_rmse_m']['mean']:.2f} cm "
                f"(IMU noise seeds {used})",
                flush=True,
            )
            a.out.mkdir(parents=True, exist_ok=True)
            (a.out / "vio_ablation.json").write_text(json.dumps(results, indent=2) + "\n")
            (a.out / "vio_ablation.md").write_text(table(results))
    summ = summary(results, rows)
    (a.out / "vio_ablation.md").write_text(table(results) + "\n" + summary_table(summ))
    print("mean ATE SE(3) over sequences (cm): " + ", ".join(f"{r} {100 * v['mean']:.2f}" for r, v in summ.items()))
    return 0


def summary(results: dict[str, dict[str, dict]], rows: list[str]) -> dict[str, dict[str, float]]:
    """Per row, over the sequences (each the mean over its seeds) of ATE SE(3) in metres: mean,
    median, worst, and on how many sequences the row has the lowest mean ATE of ``rows``."""
    key = "keyframes/ate_se3_rmse_m"
    ate = {row: np.array([results[s][row]["stats"][key]["mean"] for s in results]) for row in rows}
    best = np.argmin(np.stack([ate[r] for r in rows]), axis=0)
    return {
        row: {
            "mean": float(v.mean()),
            "median": float(np.median(v)),
            "max": float(v.max()),
            "lowest_on": int(np.sum(best == i)),
            "sequences": len(v),
        }
        for i, (row, v) in enumerate(ate.items())
    }


def summary_table(summ: dict[str, dict[str, float]]) -> str:
    """Markdown of ``summary``, in cm."""
    n = next(iter(summ.values()))["sequences"] if summ else 0
    head = (
        f"| row | mean ATE SE(3) over {n} sequences cm | median cm | worst cm | lowest on |\n"
        "|---|---:|---:|---:|---:|\n"
    )
    return head + "".join(
        f"| {r} | {100 * v['mean']:.2f} | {100 * v['median']:.2f} | {100 * v['max']:.2f} | "
        f"{v['lowest_on']} of {v['sequences']} |\n"
        for r, v in summ.items()
    )


if __name__ == "__main__":
    raise SystemExit(main())
