"""Put the shipped R6 / R2 refiners where the runner's ``cpu`` preset keeps its R6 / R2 trainings,
so readout rows (``R6-lk``, ``R2-lk``, ...) and re-evaluations on other held-out sets reuse them
instead of retraining (~25 min each on 2 cores).

The shipped files were made by exactly these rows of the ``cpu`` preset (kltnet_jax/weights/README.md;
retraining reproduces them, experiments/results/cpu_2026-12-15/README.md), so the runner finds a
finished training of the right step count and evaluates it::

    python -m experiments.seed_from_shipped --out runs/readout_eval2
    python -m experiments.run --preset cpu --out runs/readout_eval2 --train-data data/train \\
        --eval-data data/eval2 --flow-weights kltnet_jax/weights/coarse_flow.msgpack --only R6,R6-lk,KLT

``--train-data`` must name the same path in both commands (it is part of the training's config
hash); the data themselves are not read when the training is found finished.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

from experiments import configs
from experiments.run import SEEDED_RECORD, training_dir
from kltnet_jax.io import read_params_metadata


@dataclasses.dataclass(frozen=True)
class Args:
    out: Path
    """Run directory of the ``cpu`` preset to seed."""
    train_data: Path = Path("data/train")
    """The ``--train-data`` the runner will be given."""
    r6: Path | None = None
    """Seed R6 with this exported weights file instead of the shipped one (e.g. a checkpoint of a
    longer campaign, ``kltnet_jax.train.refiner.export_checkpoint``): the readout rows then
    evaluate it."""
    r2: Path | None = None
    """The same for R2."""


def seed(args: Args) -> list[Path]:
    from kltnet_jax.pretrained import SHIPPED

    cfg = configs.make_experiment(
        "cpu", args.out, train_data=args.train_data, eval_data=Path("unused"), flow_weights=SHIPPED["coarse_flow"]
    )
    rows = configs.make_rows(cfg.base)
    made = []
    for row, key, given in (("R6", "refiner", args.r6), ("R2", "refiner_fixed", args.r2)):
        src = SHIPPED[key] if given is None else Path(given)
        if not src.is_file() or not src.with_suffix(".json").is_file():
            raise FileNotFoundError(f"{src}: need the weights file and its .json sidecar")
        wd = training_dir(Path(args.out).absolute(), rows[row], cfg.train_data)
        wd.mkdir(parents=True, exist_ok=True)
        for ext in (".msgpack", ".json"):
            shutil.copy(src.with_suffix(ext), wd / ("refiner" + ext))
        record = wd / SEEDED_RECORD
        if given is None:
            record.unlink(missing_ok=True)  # the shipped files were made by this very row
        else:
            meta = read_params_metadata(src)
            record.write_text(
                json.dumps(
                    {"source": str(src.absolute()), "sha256": meta.get("sha256"), "steps": meta.get("steps")}, indent=2
                )
                + "\n"
            )
        made.append(wd)
        print(f"{row}: {wd}")
    return made


if __name__ == "__main__":
    import tyro

    seed(tyro.cli(Args))
