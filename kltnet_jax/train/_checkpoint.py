"""Checkpoints of a run (orbax) and single-file exported weights (flax msgpack + JSON sidecar).

Layout of a run directory::

    workdir/
      config.json                  resolved config (written by ``fit``)
      metrics.jsonl                one JSON object per logged step
      checkpoints/<step>/params    orbax pytree of the parameters
      checkpoints/<step>/opt_state orbax pytree of the optimiser state
      checkpoints/<step>/meta      JSON: step, PRNG key data, cumulative wall time

Parameters are their own checkpoint item so inference restores them without knowing the
optimiser (``load_params``). Exported weights (one msgpack file and its JSON sidecar) are
``kltnet_jax.io``'s; ``load_params`` reads them too.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import orbax.checkpoint as ocp

from kltnet_jax.io import load_exported_params

CHECKPOINT_DIR = "checkpoints"
_ITEMS = ("params", "opt_state", "meta")


def _abstract(tree):
    return jax.tree.map(ocp.utils.to_shape_dtype_struct, tree)


class RunCheckpoints:
    """The orbax ``CheckpointManager`` of ``workdir/checkpoints``, keeping the last ``keep`` steps.

    Saving is synchronous: the loop donates the state's buffers to the next step, and an async save
    may still be reading them on the host backend, where device and host memory are the same.
    """

    def __init__(self, workdir: str | os.PathLike, keep: int = 3, *, read_only: bool = False):
        self.directory = Path(workdir).absolute() / CHECKPOINT_DIR
        options = ocp.CheckpointManagerOptions(
            max_to_keep=keep,
            enable_async_checkpointing=False,
            create=not read_only,
            read_only=read_only,
        )
        self._mngr = ocp.CheckpointManager(self.directory, options=options, item_names=_ITEMS)

    def latest_step(self) -> int | None:
        return self._mngr.latest_step()

    def all_steps(self) -> list[int]:
        return list(self._mngr.all_steps())

    def save(self, step: int, params, opt_state, meta: Mapping[str, Any]) -> bool:
        """Save ``step``; a step already on disk is left as it is (returns False)."""
        if step in self._mngr.all_steps():
            return False
        saved = self._mngr.save(
            step,
            args=ocp.args.Composite(
                params=ocp.args.StandardSave(params),
                opt_state=ocp.args.StandardSave(opt_state),
                meta=ocp.args.JsonSave(dict(meta)),
            ),
            force=True,
        )
        self._mngr.wait_until_finished()
        return bool(saved)

    def restore(self, step: int, params_like, opt_state_like) -> tuple[Any, Any, dict[str, Any]]:
        """Restore ``step`` into the structure (and dtypes) of the given example trees.

        The targets matter for the optimiser state: without one orbax returns plain dicts and lists
        in place of optax's named tuples.
        """
        r = self._mngr.restore(
            step,
            args=ocp.args.Composite(
                params=ocp.args.StandardRestore(_abstract(params_like)),
                opt_state=ocp.args.StandardRestore(_abstract(opt_state_like)),
                meta=ocp.args.JsonRestore(),
            ),
        )
        return r.params, r.opt_state, dict(r.meta)

    def restore_meta(self, step: int) -> dict[str, Any]:
        return dict(self._mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore())).meta)

    def close(self) -> None:
        self._mngr.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _resolve_checkpoint(path: Path, step: int | None) -> Path:
    """The ``params`` item folder of a checkpoint, given a workdir, its ``checkpoints`` folder or
    one step's folder."""
    if (path / "params").is_dir():
        if step is not None:
            raise ValueError(f"{path} is one step's checkpoint; step= applies to a run directory")
        return path / "params"
    if (path / CHECKPOINT_DIR).is_dir():
        workdir = path
    elif path.name == CHECKPOINT_DIR:
        workdir = path.parent
    else:
        raise FileNotFoundError(f"{path} is neither a run directory nor an orbax checkpoint")
    with RunCheckpoints(workdir, read_only=True) as ckpts:
        steps = ckpts.all_steps()
    if not steps:
        raise FileNotFoundError(f"no checkpoints under {workdir / CHECKPOINT_DIR}")
    chosen = max(steps) if step is None else step
    if chosen not in steps:
        raise FileNotFoundError(f"no checkpoint of step {step} under {workdir}; steps present: {sorted(steps)}")
    return workdir / CHECKPOINT_DIR / str(chosen) / "params"


def load_params(path: str | os.PathLike, target=None, *, step: int | None = None):
    """Parameters for inference, from a run directory, its checkpoint folder, one step's folder,
    or an exported ``.msgpack`` file.

    ``target`` (an example parameter tree) restores into its structure and dtypes; without it the
    saved nested dicts are returned. For a run directory the latest checkpoint is used unless
    ``step`` names one.
    """
    path = Path(path)
    if path.is_file():
        if step is not None:
            raise ValueError("step= applies to checkpoints, not to an exported weights file")
        return load_exported_params(path, target)
    if not path.exists():
        raise FileNotFoundError(path)
    item = _resolve_checkpoint(path.absolute(), step)
    ckptr = ocp.StandardCheckpointer()
    try:
        return ckptr.restore(item, _abstract(target)) if target is not None else ckptr.restore(item)
    finally:
        ckptr.close()


def run_summary(workdir: str | os.PathLike) -> dict[str, Any]:
    """Seed, completed steps, cumulative wall time and resolved config of a run directory, for
    ``save_params``'s metadata."""
    workdir = Path(workdir)
    out: dict[str, Any] = {"workdir": str(workdir)}
    cfg_path = workdir / "config.json"
    if cfg_path.exists():
        cfg = json.loads(cfg_path.read_text())
        out["config"] = cfg
        out["seed"] = cfg.get("loop", {}).get("seed")
    with RunCheckpoints(workdir, read_only=True) as ckpts:
        step = ckpts.latest_step()
        if step is not None:
            meta = ckpts.restore_meta(step)
            out["steps"] = meta.get("step", step)
            out["wall_time_s"] = meta.get("wall_time_s")
    return out
