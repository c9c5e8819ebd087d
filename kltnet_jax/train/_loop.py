"""The training loop both stages share: jitted AdamW steps, JSON-lines metrics, orbax checkpoints,
automatic resumption, and a hard stop on a non-finite loss or gradient.

A run is reproducible step by step: the batch of update ``s`` is ``batch_fn(s)`` and its PRNG key
is ``fold_in(key(seed), s)``, so a run resumed from a checkpoint sees the same data and randomness
as one that never stopped, and ``metrics.jsonl`` ends up identical.

Data parallel on every launch (``train._parallel``): the state is replicated over a 1-D mesh of
all devices (``LoopConfig.num_devices``), each batch is split along its leading axis, and the
step is one jitted SPMD program whose gradient all-reduce XLA inserts; one device is the same code.
Batches are built ahead in a background thread (``LoopConfig.prefetch``, ``train._prefetch``).
"""

from __future__ import annotations

import dataclasses
import datetime
import functools
import json
import signal
import sys
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm.auto import tqdm

from kltnet_jax._malloc import tune_malloc
from kltnet_jax.io import NO_DEFAULT, config_differences, field_defaults, jsonable

from ._checkpoint import RunCheckpoints
from ._config import LoopConfig, OptimConfig
from ._metrics import METRICS_FILE, MetricsWriter
from ._optim import make_optimizer, make_schedule
from ._parallel import data_mesh, is_primary, replicate, replicated, shard_batch
from ._prefetch import Prefetcher

CONFIG_FILE = "config.json"

# loss_fn(params, batch, key) -> (scalar loss, {name: scalar}); pure and jittable.
LossFn = Callable[[Any, Any, jax.Array], tuple[jax.Array, Mapping[str, jax.Array]]]
BatchFn = Callable[[int], Any]
EvalFn = Callable[[Any, int], Mapping[str, float]]

_BUILTIN_METRICS = ("loss", "grad_norm", "param_norm", "update_norm", "lr")


@flax.struct.dataclass
class TrainState:
    """Everything an update changes, plus the run's base PRNG key (which it does not)."""

    step: jax.Array
    """int32 scalar: number of completed updates."""
    params: Any
    opt_state: Any
    key: jax.Array
    """Typed PRNG key of the run; update ``s`` uses ``fold_in(key, s)``."""


class NonFiniteLossError(FloatingPointError):
    """The loss or the gradient of one update was NaN or infinite; the run stopped there.

    The bad update was not applied and nothing was saved, so ``workdir``'s latest checkpoint
    (``last_checkpoint_step``, None if there is none yet) is the last good state.
    """

    def __init__(self, step: int, metrics: Mapping[str, float], last_checkpoint_step: int | None, workdir: Path):
        self.step = step
        self.metrics = dict(metrics)
        self.last_checkpoint_step = last_checkpoint_step
        self.workdir = workdir
        bad = sorted(k for k, v in self.metrics.items() if not np.isfinite(v))
        kept = (
            f"the last good checkpoint is step {last_checkpoint_step} in {workdir}"
            if last_checkpoint_step is not None
            else f"no checkpoint had been saved yet in {workdir}"
        )
        super().__init__(
            f"non-finite loss or gradient at step {step} (update on batch_fn({step - 1})): "
            f"loss={self.metrics.get('loss')}, grad_norm={self.metrics.get('grad_norm')}; "
            f"non-finite metrics: {bad}. The update was not applied and no checkpoint was written; {kept}."
        )


class ConfigMismatchError(ValueError):
    """``workdir/config.json`` records another experiment than the one being resumed."""


@dataclasses.dataclass(frozen=True)
class FitResult:
    """What ``fit`` returns."""

    state: TrainState
    """Final training state (``state.params`` are the trained parameters)."""
    last_metrics: dict[str, float]
    """Metrics of the last update run in this call (empty if nothing ran)."""
    resumed_from: int | None
    """Step of the checkpoint this call resumed from, None for a fresh run."""
    steps_run: int
    """Updates run in this call."""
    wall_time_s: float
    """Cumulative wall time of the run over all its resumptions."""
    num_compiles: int
    """How often the train step was traced in this call: 1, or 0 when an earlier ``fit`` in this
    process compiled the same ``loss_fn`` and ``optim`` for the same batch shapes; more means the
    batch shapes or dtypes changed between steps."""

    @property
    def params(self):
        return self.state.params


def run_identity(record: dict[str, Any]) -> dict[str, Any]:
    """A run's ``config.json`` record less the experiment's ``workdir``: where a run lies is not
    what it runs, so a run directory moved or restored elsewhere is the same run (``fit``'s resume
    check and ``experiments.campaign restore`` both compare this)."""
    exp = record.get("experiment")
    if isinstance(exp, dict) and "workdir" in exp:
        record = {**record, "experiment": {k: v for k, v in exp.items() if k != "workdir"}}
    return record


def _check_and_write_config(
    workdir: Path, record: dict[str, Any], allow_change: bool, defaults: Any = NO_DEFAULT
) -> None:
    path = workdir / CONFIG_FILE
    if path.exists() and not allow_change:
        old = json.loads(path.read_text())
        # Loop settings other than the seed (logging, progress bar, ...) may change on resume, and
        # so may the experiment's workdir (run_identity).
        keys = ("optim", "experiment")
        old_id, new_id = run_identity(old), run_identity(record)
        diffs = config_differences({k: old_id.get(k) for k in keys}, {k: new_id.get(k) for k in keys}, defaults)
        if old.get("loop", {}).get("seed") != record["loop"]["seed"]:
            diffs.append(f"loop.seed: {old.get('loop', {}).get('seed')!r} -> {record['loop']['seed']!r}")
        if diffs:
            raise ConfigMismatchError(
                f"{path} records a different experiment than this run ({'; '.join(diffs)}); use a new "
                f"workdir, or pass LoopConfig(allow_config_change=True) to resume anyway."
            )
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(record, indent=2, sort_keys=True) + "\n")
    tmp.replace(path)


def make_train_step(loss_fn: LossFn, tx: optax.GradientTransformation, schedule: optax.Schedule, counter=None):
    """The un-jitted update ``(state, batch) -> (state, metrics)``.

    ``metrics["finite"]`` says whether loss and gradient were finite; if not, the returned state is
    the input state (the update is discarded inside the step, so a donated state stays usable).
    """

    def train_step(state: TrainState, batch) -> tuple[TrainState, dict[str, jax.Array]]:
        if counter is not None:
            counter[0] += 1  # runs at trace time only: counts compilations
        key = jax.random.fold_in(state.key, state.step)
        (loss, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params, batch, key)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        grad_norm = optax.tree.norm(grads)
        finite = jnp.isfinite(loss) & jnp.isfinite(grad_norm)

        def keep_if_finite(new, old):
            return jax.tree.map(lambda a, b: jnp.where(finite, a, b), new, old)

        new_state = state.replace(
            step=jnp.where(finite, state.step + 1, state.step),
            params=keep_if_finite(params, state.params),
            opt_state=keep_if_finite(opt_state, state.opt_state),
        )
        metrics = {
            "loss": loss,
            "grad_norm": grad_norm,
            "param_norm": optax.tree.norm(params),
            "update_norm": optax.tree.norm(updates),
            # The rate optax used for this update: its count equals state.step.
            "lr": schedule(state.step),
        }
        for name, value in dict(aux).items():
            if name in _BUILTIN_METRICS or name == "finite":
                raise ValueError(f"loss_fn's aux metric {name!r} clashes with a built-in metric name")
            value = jnp.asarray(value)
            if value.shape != ():
                raise ValueError(f"loss_fn's aux metric {name!r} must be a scalar, got shape {value.shape}")
            metrics[name] = value
        metrics = {k: jnp.asarray(v, jnp.float32) for k, v in metrics.items()}
        metrics["finite"] = finite
        return new_state, metrics

    return train_step


@functools.lru_cache(maxsize=6)
def compiled_train_step(loss_fn: LossFn, optim: OptimConfig, donate: bool, mesh: jax.sharding.Mesh):
    """The jitted step and its trace counter, cached so that fitting again in one process (a
    resume, a sweep, the tests) reuses the compiled executable instead of recompiling. Small,
    because each entry keeps ``loss_fn`` (and whatever it closes over) alive; six, because
    ``kltnet bench training`` holds that many steps (two dtypes, three earlier or LK variants)
    and then times ``fit`` on the first one.

    The state and the metrics come out replicated over ``mesh``; the batch comes in split along
    its leading axis, so the gradient of the batch-mean loss is an all-reduce across devices."""
    counter = [0]
    step = make_train_step(loss_fn, make_optimizer(optim), make_schedule(optim), counter)
    return jax.jit(step, donate_argnums=(0,) if donate else (), out_shardings=replicated(mesh)), counter


class _DeferredInterrupt:
    """Turns the first Ctrl-C into a flag the loop checks between steps, so the interrupt never
    lands between an update and its bookkeeping; a second Ctrl-C interrupts at once."""

    def __init__(self):
        self.requested = False
        self._previous = None

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handler)
        return self

    def _handler(self, signum, frame):
        self.requested = True
        signal.signal(signal.SIGINT, self._previous)
        print(
            "\ninterrupt: finishing the current step, then saving a checkpoint; "
            "press Ctrl-C again to stop at once (without saving)",
            file=sys.stderr,
            flush=True,
        )

    def __exit__(self, *exc):
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)


class _NoMetrics:
    """The metrics writer of the non-primary processes."""

    def truncate_after(self, step: int) -> int:
        return 0

    def write(self, step: int, metrics) -> None:
        pass

    def close(self) -> None:
        pass


def _is_intact(state: TrainState) -> bool:
    return not any(getattr(x, "is_deleted", lambda: False)() for x in jax.tree.leaves(state))


def fit(
    loss_fn: LossFn,
    init_params,
    batch_fn: BatchFn,
    workdir: str | Path,
    *,
    optim: OptimConfig,
    loop: LoopConfig = LoopConfig(),
    config: Any = None,
    eval_fn: EvalFn | None = None,
) -> FitResult:
    """Train ``init_params`` for ``optim.total_steps`` updates, resuming from ``workdir`` if it
    holds checkpoints.

    Args:
      loss_fn: ``(params, batch, key) -> (loss, aux)``, pure and jittable; ``aux`` maps names to
        scalars logged beside the built-in metrics (loss, grad_norm, param_norm, update_norm, lr).
      init_params: initial parameter pytree (ignored, apart from its structure, when resuming).
        It is copied, so donation never invalidates the caller's arrays.
      batch_fn: ``step -> batch`` for the 0-based update index; must be a deterministic function of
        the step (and the data seed) for resumption to reproduce an uninterrupted run. Batches must
        keep their shapes and dtypes, or the step recompiles.
      workdir: run directory (created): ``config.json``, ``metrics.jsonl``, ``checkpoints/``.
      optim, loop: optimiser and loop settings.
      config: the experiment's own config (a dataclass or JSON-able), recorded in ``config.json``
        and checked on resume.
      eval_fn: optional ``(params, step) -> {name: float}`` run every ``loop.eval_every`` steps;
        its values are logged with an ``eval/`` prefix.

    Raises:
      NonFiniteLossError: the loss or gradient of an update was not finite (nothing saved).
      ConfigMismatchError: ``workdir`` belongs to another experiment.
      KeyboardInterrupt: re-raised after saving a checkpoint of the last completed step.
    """
    tune_malloc()  # each step's temporaries from the heap, not fresh pages (kltnet_jax._malloc)
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    record = {"optim": jsonable(optim), "loop": jsonable(loop), "experiment": jsonable(config)}
    # In a multi-process run every process reads the same workdir; only the first one writes the
    # config, the metrics and the progress bar (orbax coordinates the checkpoints itself).
    primary = is_primary()
    if primary:
        defaults = {"optim": field_defaults(optim), "experiment": field_defaults(config)}
        _check_and_write_config(workdir, record, loop.allow_config_change, defaults)

    tx = make_optimizer(optim)
    mesh = data_mesh(loop.num_devices)
    try:
        step_fn, counter = compiled_train_step(loss_fn, optim, loop.donate, mesh)
    except TypeError:  # an unhashable loss_fn (e.g. a mutable callable object): no reuse
        step_fn, counter = compiled_train_step.__wrapped__(loss_fn, optim, loop.donate, mesh)
    traces_before = counter[0]

    # A copy, because the first donated step would otherwise delete the caller's arrays.
    params = jax.tree.map(jnp.array, init_params)
    opt_state = tx.init(params)
    ckpts = RunCheckpoints(workdir, keep=loop.keep_checkpoints)
    writer = MetricsWriter(workdir / METRICS_FILE) if primary else _NoMetrics()
    try:
        resumed_from = ckpts.latest_step()
        if resumed_from is None:
            start, wall_before, key = 0, 0.0, jax.random.key(loop.seed)
        else:
            params, opt_state, meta = ckpts.restore(resumed_from, params, opt_state)
            start, wall_before = int(meta["step"]), float(meta["wall_time_s"])
            key = jax.random.wrap_key_data(jnp.asarray(meta["key_data"], jnp.uint32))
        # Lines past the restored step belong to updates that are about to be re-run.
        writer.truncate_after(start)
        state = replicate(
            TrainState(step=jnp.asarray(start, jnp.int32), params=params, opt_state=opt_state, key=key), mesh
        )

        total = optim.total_steps
        t0 = time.perf_counter()
        completed = start  # updates whose metrics and checkpoint bookkeeping are done
        last_saved = resumed_from
        last_metrics: dict[str, float] = {}

        def save(step: int) -> None:
            nonlocal last_saved
            meta = {
                "step": step,
                "key_data": np.asarray(jax.random.key_data(state.key)).tolist(),
                "wall_time_s": wall_before + time.perf_counter() - t0,
                "time": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
            }
            ckpts.save(step, state.params, state.opt_state, meta)
            last_saved = step

        bar = tqdm(
            total=total, initial=start, disable=not (loop.progress and primary), desc=workdir.name, dynamic_ncols=True
        )
        prefetch = Prefetcher(lambda s: shard_batch(batch_fn(s), mesh), start, total, loop.prefetch)
        with _DeferredInterrupt() as interrupt, prefetch:
            try:
                for s, batch in prefetch:
                    state, metrics = step_fn(state, batch)
                    metrics = {k: v.item() for k, v in jax.device_get(metrics).items()}
                    if not metrics.pop("finite"):
                        raise NonFiniteLossError(s + 1, metrics, last_saved, workdir)
                    done = s + 1
                    last = done == total
                    line = dict(metrics)
                    eval_due = eval_fn is not None and loop.eval_every > 0 and (done % loop.eval_every == 0 or last)
                    if eval_due:
                        line.update({f"eval/{k}": float(v) for k, v in eval_fn(state.params, done).items()})
                    if done % loop.log_every == 0 or last or eval_due:
                        writer.write(done, line)
                    if done % loop.checkpoint_every == 0 or last:
                        save(done)
                    completed, last_metrics = done, line
                    bar.set_postfix(loss=f"{metrics['loss']:.4g}", refresh=False)
                    bar.update(1)
                    if interrupt.requested:
                        raise KeyboardInterrupt
            except KeyboardInterrupt:
                # Save only a state known to be the one after `completed` updates: a second Ctrl-C
                # inside a donated step can leave it half consumed.
                if _is_intact(state) and int(state.step) == completed and completed != last_saved:
                    save(completed)
                    bar.write(f"interrupted: saved a checkpoint of step {completed} in {workdir}")
                raise
            finally:
                bar.close()
        return FitResult(
            state=state,
            last_metrics=last_metrics,
            resumed_from=resumed_from,
            steps_run=completed - start,
            wall_time_s=wall_before + time.perf_counter() - t0,
            num_compiles=counter[0] - traces_before,
        )
    finally:
        writer.close()
        ckpts.close()
