"""Readout copies of an exported refiner, for commands that take a weights file and no readout
overrides (``kltnet vio --refiner PATH``): ``<name>_lk`` runs the LK readout with the learned W
(``kltnet_jax.pretrained.LK_READOUT``, what the shipped tracker runs), ``<name>_lkH`` the LK readout
with the Hessian W at the gain recorded in the export's sidecar
(``python -m experiments.calibrate_lk_weights --write``).  Each copy is the same parameters with a
sidecar whose readout fields differ; readout fields own no parameters, so both load as trained::

    python -m experiments.lk_sidecars runs/campaign_r2_mix_eval/r2.msgpack --out runs/r2vio --name r2
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

from kltnet_jax.pretrained import HESSIAN_WEIGHTS, LK_READOUT, hessian_gain


@dataclasses.dataclass(frozen=True)
class Args:
    weights: Path
    """An exported refiner (``.msgpack`` with its ``.json`` sidecar), Hessian-W gain calibrated."""
    out: Path
    """Folder for the copies."""
    name: str
    """Stem of the copies: ``<name>_lk`` and ``<name>_lkH``."""


def write_readout_copies(weights: Path, out: Path, name: str) -> dict[str, Path]:
    """Write ``out/<name>_lk.{msgpack,json}`` and ``out/<name>_lkH.{msgpack,json}``; returns the
    two weights paths by suffix.  Raises ``ValueError`` for weights without a calibrated gain."""
    weights, out = Path(weights), Path(out)
    meta = json.loads(weights.with_suffix(".json").read_text())
    gain = hessian_gain(meta, weights)
    out.mkdir(parents=True, exist_ok=True)
    paths = {}
    for suffix, over in (("lk", LK_READOUT), ("lkH", {**LK_READOUT, **HESSIAN_WEIGHTS, "lk_weight_gain": gain})):
        dest = out / f"{name}_{suffix}.msgpack"
        side = json.loads(json.dumps(meta))
        side["model_config"].update(over)
        side["file"] = dest.name
        shutil.copyfile(weights, dest)
        dest.with_suffix(".json").write_text(json.dumps(side, indent=1))
        paths[suffix] = dest
    return paths


def main(argv: list[str] | None = None) -> None:
    import tyro

    a = tyro.cli(Args, args=argv)
    for suffix, p in write_readout_copies(a.weights, a.out, a.name).items():
        print(f"{suffix}: {p}")


if __name__ == "__main__":
    main()
