"""The ``kltnet`` command.

Each subcommand is a thin entry point over a library function; its options are generated from a
frozen dataclass config by tyro (``kltnet <command> --help`` lists them).
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import os
import sys
from pathlib import Path

import tyro

# Benchmark sections: name -> module exposing ``run(quick: bool) -> list[Row]``.
BENCH_SECTIONS: dict[str, str] = {
    "triangulation": "kltnet_jax.bench.triangulation",
    "tracker": "kltnet_jax.bench.tracker",
    "flow": "kltnet_jax.bench.flow",
    "data_gen": "kltnet_jax.bench.data_gen",
    "training": "kltnet_jax.bench.training",
    "profile": "kltnet_jax.bench.profile",
    "vio": "kltnet_jax.bench.vio",
}


@dataclasses.dataclass(frozen=True)
class BenchConfig:
    """Run benchmark sections, print one table and write JSON."""

    sections: tuple[str, ...] = ()
    """Sections to run (positional); empty runs all of them."""
    out: Path = Path("bench.json")
    """Where the JSON report goes."""
    quick: bool = False
    """Smaller problem sizes (for tests and smoke runs); numbers are then not the quoted ones."""


def bench(cfg: BenchConfig) -> str:
    from kltnet_jax.bench._report import write_report

    names = cfg.sections or tuple(BENCH_SECTIONS)
    unknown = [n for n in names if n not in BENCH_SECTIONS]
    if unknown:
        raise SystemExit(f"kltnet bench: unknown section(s) {unknown}; choose from {sorted(BENCH_SECTIONS)}")
    rows = []
    for name in names:
        mod = importlib.import_module(BENCH_SECTIONS[name])
        rows.extend(mod.run(quick=cfg.quick))
    text = write_report(rows, cfg.out)
    print(text)
    print(f"\nwrote {cfg.out}")
    return text


def _bench_main(argv: list[str]) -> None:
    # Section names are positional for convenience: `kltnet bench triangulation --quick`.
    positional = [a for a in argv if not a.startswith("-") and a in BENCH_SECTIONS]
    rest = [a for a in argv if a not in positional]
    cfg = tyro.cli(BenchConfig, args=rest, prog="kltnet bench")
    if positional:
        cfg = dataclasses.replace(cfg, sections=tuple(positional))
    bench(cfg)


def _anticipated() -> tuple[type[BaseException], ...]:
    from data_gen.storage import DatasetError

    return (OSError, ValueError, DatasetError)


# Subcommands: name -> (module, function taking argv, one-line help).
COMMANDS: dict[str, tuple[str, str, str]] = {
    "bench": ("kltnet_jax.cli", "_bench_main", "benchmarks: prints a table, writes JSON"),
    "demo": ("kltnet_jax.cli", "_demo_main", "track a generated held-out sequence with KLTNet and OpenCV KLT"),
    "track": ("kltnet_jax.cli", "_track_main", "track a folder of images or a video; CSV/JSON lines out"),
    "train-flow": ("kltnet_jax.cli", "_train_flow_main", "stage 1: train CoarseFlowNet"),
    "train-refiner": ("kltnet_jax.cli", "_train_refiner_main", "stage 2: train TriPatchRefiner"),
    "eval-flow": ("kltnet_jax.cli", "_eval_flow_main", "stage 1: flow EPE vs OpenCV DIS/Farneback"),
    "probe-refiner": (
        "kltnet_jax.cli",
        "_probe_main",
        "precision probes of refiner weights (identical, shifted, one step from GT)",
    ),
    "vio": (
        "kltnet_jax.cli",
        "_vio_main",
        "visual-inertial odometry (GTSAM) on a EuRoC-layout sequence; ATE/RPE (evo)",
    ),
}


def _vio_main(argv: list[str]) -> None:
    from kltnet_jax.commands.vio import VioArgs, run_vio_command

    # SEQUENCE is positional for convenience: `kltnet vio seq/ --out DIR`.
    if argv and not argv[0].startswith("-"):
        argv = ["--sequence", argv[0], *argv[1:]]
    args = tyro.cli(VioArgs, args=argv, prog="kltnet vio")
    run_vio_command(args)
    print((Path(args.out) / "metrics.md").read_text())
    print(f"wrote {args.out}")


def _probe_main(argv: list[str]) -> None:
    from kltnet_jax.commands.probe import ProbeConfig, probe_main

    probe_main(tyro.cli(ProbeConfig, args=argv, prog="kltnet probe-refiner"))


def _demo_main(argv: list[str]) -> None:
    from kltnet_jax.commands.demo import DemoConfig, run_demo

    run_demo(tyro.cli(DemoConfig, args=argv, prog="kltnet demo"))


def _track_main(argv: list[str]) -> None:
    from kltnet_jax.commands.track import TrackArgs, run_track

    # INPUT is positional for convenience: `kltnet track frames/ --out DIR`.
    if argv and not argv[0].startswith("-"):
        argv = ["--input", argv[0], *argv[1:]]
    path = run_track(tyro.cli(TrackArgs, args=argv, prog="kltnet track"))
    print(f"wrote {path}")


def _train_flow_main(argv: list[str]) -> None:
    from kltnet_jax.train import initialize_distributed
    from kltnet_jax.train.flow import FlowTrainConfig, train_flow

    cfg = tyro.cli(FlowTrainConfig, args=argv, prog="kltnet train-flow")
    initialize_distributed()  # a no-op unless launched as several processes (README)
    res = train_flow(cfg)
    print(f"trained {res.steps_run} steps in {res.wall_time_s:.0f} s; weights: {cfg.workdir / 'coarse_flow.msgpack'}")


def _train_refiner_main(argv: list[str]) -> None:
    from kltnet_jax.commands.train_refiner import TrainRefinerArgs, run_train_refiner

    run_train_refiner(tyro.cli(TrainRefinerArgs, args=argv, prog="kltnet train-refiner"))


def _eval_flow_main(argv: list[str]) -> None:
    from kltnet_jax.eval.flow import FlowEvalConfig, evaluate_flow, write_report

    cfg = tyro.cli(FlowEvalConfig, args=argv, prog="kltnet eval-flow")
    predictor = desc = None
    if cfg.weights is not None and Path(cfg.weights).is_dir():
        from kltnet_jax.train.flow import load_run_flow_predictor

        predictor, desc = load_run_flow_predictor(cfg.weights)
    print(write_report(evaluate_flow(cfg, predictor=predictor, weights_description=desc), cfg.out))
    print(f"wrote {cfg.out} and {cfg.out.with_suffix('.md')}")


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(prog="kltnet", description="KLTNet in JAX.")
    parser.add_argument(
        "command",
        choices=sorted(COMMANDS),
        help="; ".join(f"{k}: {v[2]}" for k, v in sorted(COMMANDS.items())),
    )
    if not argv or argv[0] in ("-h", "--help"):
        parser.print_help()
        raise SystemExit(0 if argv else 2)
    args = parser.parse_args(argv[:1])
    module, func, _ = COMMANDS[args.command]
    # Before anything compiles: JAX decides once per process whether it uses the cache.
    from kltnet_jax._compile_cache import compile_counts, enable_compilation_cache

    enable_compilation_cache()
    compile_counts()
    from kltnet_jax._malloc import tune_malloc

    tune_malloc()  # before the first large allocation (kltnet_jax._malloc)
    try:
        getattr(importlib.import_module(module), func)(argv[1:])
    except _anticipated() as e:
        # Bad input the commands check for (missing or unreadable files, malformed datasets, bad
        # values): one line naming it, exit code 1.  KLTNET_TRACEBACK=1 shows the traceback.
        if os.environ.get("KLTNET_TRACEBACK", "").strip() not in ("", "0"):
            raise
        raise SystemExit(f"kltnet {args.command}: {type(e).__name__}: {e}") from None


if __name__ == "__main__":
    main()
