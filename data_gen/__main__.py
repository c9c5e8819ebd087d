"""``python -m data_gen --out DIR --sequences N --frames T --seed S [--preset P] [--format F] [--verify]``."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import Literal

import tyro

from .euroc_write import write_euroc_dataset
from .presets import preset
from .storage import DatasetError, verify_dataset, write_dataset


@dataclasses.dataclass(frozen=True)
class Args:
    """Generate (or resume, or verify) a synthetic RGB-D + pose dataset with GT tracks."""

    out: Path
    """Dataset directory (created; a rerun resumes and skips finished sequences)."""
    preset: Literal[
        "train",
        "train_mix",
        "train_real",
        "eval",
        "eval_fast",
        "lowtex",
        "train_lowtex",
        "vio",
        "vio_fast",
        "vio_lowtex",
        "debug",
    ] = "train"
    """Named configuration (see data_gen/presets.py)."""
    format: Literal["native", "euroc"] = "native"
    """On-disk layout: ``native`` (data_gen/storage.py) or ``euroc`` (EuRoC ASL ``mav0/`` with a simulated
    IMU per sequence, plus depth and GT tracks in ``kltnet_extra/``; presets without an IMU get the
    default ImuConfig)."""
    sequences: int | None = None
    """Number of sequences (default: the preset's)."""
    frames: int | None = None
    """Frames per sequence (default: the preset's)."""
    seed: int = 0
    """Base seed; sequence i uses (seed, preset salt, i)."""
    width: int | None = None
    """Image width (default: the preset's, 640)."""
    height: int | None = None
    """Image height (default: the preset's, 480)."""
    trajectory: Path | None = None
    """A EuRoC folder with ``imu0`` and a 17-column ground truth (no images needed): render along its
    real trajectory and keep its real IMU samples (``data_gen.semireal``; needs ``--format euroc``)."""
    verify: bool = False
    """Only check every file of an existing dataset against its checksums; exit 1 on any problem."""


def main(argv: list[str] | None = None) -> int:
    args = tyro.cli(Args, args=argv, prog="python -m data_gen")
    if args.verify:
        problems = verify_dataset(args.out)
        for p in problems:
            print(f"error: {p}", file=sys.stderr)
        print(f"{args.out}: {'OK' if not problems else f'{len(problems)} problem(s)'}")
        return 1 if problems else 0
    cfg = preset(
        args.preset, sequences=args.sequences, frames=args.frames, seed=args.seed, width=args.width, height=args.height
    )
    from tqdm import tqdm

    with tqdm(total=cfg.sequences, unit="seq", desc=f"data_gen {args.preset}") as bar:

        def progress(done: int, total: int) -> None:
            bar.update(done - bar.n)

        try:
            if args.trajectory is not None:
                if args.format != "euroc":
                    raise DatasetError("--trajectory writes the EuRoC layout: add --format euroc")
                from .semireal import write_semireal_dataset

                write_semireal_dataset(args.out, cfg, args.trajectory, preset=args.preset, progress=progress)
            else:
                write = write_euroc_dataset if args.format == "euroc" else write_dataset
                write(args.out, cfg, preset=args.preset, progress=progress)
        except DatasetError as e:
            print(f"error: {e}", file=sys.stderr)
            return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
