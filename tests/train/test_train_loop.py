"""The shared training loop: learning, metrics, resumption after crashes and interrupts, and the
stop on a non-finite loss."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import signal

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import tyro

from kltnet_jax.train import (
    AugmentConfig,
    ConfigMismatchError,
    LoopConfig,
    NonFiniteLossError,
    OptimConfig,
    RunCheckpoints,
    fit,
    load_params,
    make_schedule,
    read_metrics,
    read_params_metadata,
    run_summary,
    save_params,
)
from kltnet_jax.train._loop import compiled_train_step
from kltnet_jax.train._prefetch import Prefetcher


def _assert_trees_equal(a, b):
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def _run(tiny, workdir, optim, loop, batch_fn=None, **kw):
    return fit(tiny.loss_fn, tiny.init_params(), batch_fn or tiny.batch_fn, workdir, optim=optim, loop=loop, **kw)


def test_fit_learns_and_logs(tiny, optim, loop, tmp_path):
    """Loss falls well below its start; every step has one line with all metrics; the step
    compiles once; the logged lr is the configured schedule at the 0-based update count."""
    compiled_train_step.cache_clear()  # count this run's compilations, not whether another test ran first
    optim = dataclasses.replace(optim, total_steps=60)
    loop = dataclasses.replace(loop, checkpoint_every=10, keep_checkpoints=3, eval_every=25)
    held_out = tiny.batch_fn(10_000)

    def eval_fn(params, step):
        return {"mse": float(tiny.loss_fn(params, held_out, jax.random.key(0))[0])}

    res = _run(tiny, tmp_path, optim, loop, config={"model": "tiny", "hidden": 16}, eval_fn=eval_fn)
    rows = read_metrics(tmp_path)
    assert [r["step"] for r in rows if "eval/mse" in r] == [25, 50, 60]
    assert [r["step"] for r in rows] == list(range(1, 61))
    assert {"loss", "grad_norm", "param_norm", "update_norm", "lr", "mae"} <= set(rows[0])
    first = np.mean([r["loss"] for r in rows[:3]])
    last = np.mean([r["loss"] for r in rows[-3:]])
    assert last < 0.2 * first, (first, last)
    assert rows[-1]["eval/mse"] < 0.2 * first  # it generalises to a held-out batch
    sched = make_schedule(optim)
    np.testing.assert_allclose([r["lr"] for r in rows], [float(sched(s)) for s in range(60)], rtol=1e-5)
    assert rows[0]["lr"] == 0.0 and rows[0]["update_norm"] == 0.0  # warm-up starts at lr 0
    assert res.num_compiles == 1
    assert res.steps_run == 60 and res.resumed_from is None and int(res.state.step) == 60
    cfg = json.loads((tmp_path / "config.json").read_text())
    assert cfg["optim"]["total_steps"] == 60 and cfg["experiment"] == {"model": "tiny", "hidden": 16}
    assert cfg["loop"]["seed"] == loop.seed
    # The final checkpoint exists; the periodic ones beyond keep_checkpoints were removed.
    with RunCheckpoints(tmp_path, read_only=True) as ck:
        assert ck.all_steps() == [40, 50, 60]


def test_checkpoint_roundtrip_is_exact(tiny, optim, loop, tmp_path):
    res = _run(tiny, tmp_path, optim, loop)
    tx_state = res.state.opt_state
    with RunCheckpoints(tmp_path, read_only=True) as ck:
        assert ck.latest_step() == 12
        params, opt_state, meta = ck.restore(12, tiny.init_params(), tx_state)
    _assert_trees_equal(params, res.params)
    _assert_trees_equal(opt_state, tx_state)  # also the optax named-tuple structure
    assert meta["step"] == 12 and meta["wall_time_s"] > 0
    np.testing.assert_array_equal(meta["key_data"], np.asarray(jax.random.key_data(jax.random.key(loop.seed))))
    # Inference loading: from the run directory, its checkpoint folder, or one step's folder.
    _assert_trees_equal(load_params(tmp_path, tiny.init_params()), res.params)
    _assert_trees_equal(load_params(tmp_path / "checkpoints" / "12"), res.params)
    older = load_params(tmp_path / "checkpoints", step=8)
    assert not np.array_equal(older["Dense_0"]["kernel"], res.params["Dense_0"]["kernel"])
    with pytest.raises(FileNotFoundError, match="step 5"):
        load_params(tmp_path, step=5)


def test_exported_weights_roundtrip(tiny, optim, loop, tmp_path):
    """One msgpack file plus a JSON sidecar saying how the weights were made."""
    res = _run(tiny, tmp_path / "run", optim, loop)
    out = tmp_path / "weights" / "tiny.msgpack"
    side = save_params(out, res.params, {"command": "kltnet train-tiny --seed 7", **run_summary(tmp_path / "run")})
    assert side == tmp_path / "weights" / "tiny.json"
    _assert_trees_equal(load_params(out), res.params)
    _assert_trees_equal(load_params(out, tiny.init_params()), res.params)
    meta = read_params_metadata(out)
    assert meta["command"] == "kltnet train-tiny --seed 7" and meta["seed"] == 7 and meta["steps"] == 12
    assert meta["wall_time_s"] > 0 and meta["param_count"] == 4 * 16 + 16 + 16 + 1
    assert meta["sha256"] == hashlib.sha256(out.read_bytes()).hexdigest()
    assert {"hostname", "cpu_count", "jax"} <= set(meta["machine"])
    assert meta["config"]["optim"]["total_steps"] == 12


def test_resume_after_crash_reproduces_uninterrupted_run(tiny, optim, loop, tmp_path):
    """Crash (an exception in the data pipeline) at step 7: the run restarts from checkpoint 4,
    drops the metric lines of steps 5-7 and re-runs them; metrics.jsonl and the final parameters
    equal those of a run that never stopped, bit for bit."""
    compiled_train_step.cache_clear()
    ref = _run(tiny, tmp_path / "ref", optim, loop)
    assert ref.num_compiles == 1

    def crashing(step):
        if step == 7:
            raise RuntimeError("disk went away")
        return tiny.batch_fn(step)

    with pytest.raises(RuntimeError, match="disk went away"):
        _run(tiny, tmp_path / "run", optim, loop, batch_fn=crashing)
    assert [r["step"] for r in read_metrics(tmp_path / "run")] == list(range(1, 8))
    res = _run(tiny, tmp_path / "run", optim, loop)
    assert res.resumed_from == 4 and res.steps_run == 8
    assert res.num_compiles == 0  # the step compiled for the reference run is reused
    assert (tmp_path / "run" / "metrics.jsonl").read_text() == (tmp_path / "ref" / "metrics.jsonl").read_text()
    _assert_trees_equal(res.params, ref.params)
    _assert_trees_equal(res.state.opt_state, ref.state.opt_state)
    # Resuming a finished run does nothing.
    again = _run(tiny, tmp_path / "run", optim, loop)
    assert again.steps_run == 0 and again.resumed_from == 12
    _assert_trees_equal(again.params, ref.params)


@pytest.mark.parametrize("prefetch", [0, 2])
@pytest.mark.parametrize("how", ["exception", "signal"])
def test_interrupt_saves_last_step_and_resumes(tiny, optim, loop, tmp_path, how, prefetch):
    """Ctrl-C: a KeyboardInterrupt raised in batch_fn(6) saves step 6 (the last completed update),
    with or without prefetching (the exception is delivered at the step it belongs to).  A real
    SIGINT during batch_fn(6) lets the update in flight finish first: update 7 without
    prefetching; with it, batch 6 is built while an earlier update runs, so an earlier step.
    Either way the resumed run equals the uninterrupted one."""
    loop = dataclasses.replace(loop, prefetch=prefetch)
    ref = _run(tiny, tmp_path / "ref", optim, loop)

    def interrupting(step):
        if step == 6:
            if how == "exception":
                raise KeyboardInterrupt
            os.kill(os.getpid(), signal.SIGINT)
        return tiny.batch_fn(step)

    with pytest.raises(KeyboardInterrupt):
        _run(tiny, tmp_path / "run", optim, loop, batch_fn=interrupting)
    with RunCheckpoints(tmp_path / "run", read_only=True) as ck:
        if how == "exception" or prefetch == 0:
            expected = 6 if how == "exception" else 7
            assert ck.latest_step() == expected
        else:
            expected = ck.latest_step()
            assert 6 - prefetch <= expected <= 7
    res = _run(tiny, tmp_path / "run", optim, loop)
    assert res.resumed_from == expected
    assert (tmp_path / "run" / "metrics.jsonl").read_text() == (tmp_path / "ref" / "metrics.jsonl").read_text()
    _assert_trees_equal(res.params, ref.params)


@pytest.mark.parametrize("where", ["loss", "gradient"])
def test_non_finite_stops_without_saving(tiny, optim, loop, tmp_path, where):
    """A NaN loss (or a finite loss with a NaN gradient) at update 7 (batch_fn(6)) raises
    NonFiniteLossError naming step 7; the last good checkpoint (step 4) is intact."""
    if where == "loss":
        bad = dataclasses.replace(tiny, poison_step=6)
        loss_fn = bad.loss_fn
        batch_fn = bad.batch_fn
    else:
        batch_fn = tiny.batch_fn

        def loss_fn(params, batch, key):
            loss, aux = tiny.loss_fn(params, batch, key)
            # eps = 0 on batch 6 only: sqrt(0 + 0) has value 0 but gradient 0 * inf = NaN; elsewhere
            # the term is sqrt(1) - 1 = 0 with zero gradient (a jnp.where would leak the NaN).
            eps = jnp.where(batch["x"][0, 0] == first_x_step6, 0.0, 1.0)
            w = params["Dense_1"]["bias"]
            zero = jnp.sum((w - jax.lax.stop_gradient(w)) ** 2)
            return loss + jnp.sqrt(zero + eps) - jnp.sqrt(eps), aux

        first_x_step6 = float(tiny.batch_fn(6)["x"][0, 0])
    with pytest.raises(NonFiniteLossError, match="step 7") as err:
        fit(loss_fn, tiny.init_params(), batch_fn, tmp_path, optim=optim, loop=loop)
    assert err.value.step == 7 and err.value.last_checkpoint_step == 4
    assert "last good checkpoint is step 4" in str(err.value)
    assert not np.isfinite(err.value.metrics["loss" if where == "loss" else "grad_norm"])
    with RunCheckpoints(tmp_path, read_only=True) as ck:
        assert ck.all_steps() == [4]
    ref = _run(tiny, tmp_path / "ref", optim, loop)
    del ref
    if where == "loss":
        _assert_trees_equal(load_params(tmp_path), load_params(tmp_path / "ref", step=4))
    else:
        # The reference trains the loss without the extra (zero) term: another program, which XLA
        # may round differently in the last bit (seen: 1 ulp with the tests' XLA flags).  The
        # checkpoint of any other step would differ by ~lr, far beyond this tolerance.
        ref4 = load_params(tmp_path / "ref", step=4)
        for x, y in zip(jax.tree.leaves(load_params(tmp_path)), jax.tree.leaves(ref4)):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6, atol=0)
    assert [r["step"] for r in read_metrics(tmp_path)] == list(range(1, 7))


def test_resume_refuses_another_experiment(tiny, optim, loop, tmp_path):
    """Stopping early by a smaller total_steps is a different schedule, hence a different
    experiment: resuming it with the full total is refused unless explicitly allowed."""
    _run(tiny, tmp_path, dataclasses.replace(optim, total_steps=4), loop)
    with pytest.raises(ConfigMismatchError, match="optim"):
        _run(tiny, tmp_path, optim, loop)
    with pytest.raises(ConfigMismatchError, match="loop.seed"):
        _run(tiny, tmp_path, dataclasses.replace(optim, total_steps=4), dataclasses.replace(loop, seed=8))
    res = _run(tiny, tmp_path, optim, dataclasses.replace(loop, allow_config_change=True))
    assert res.resumed_from == 4 and int(res.state.step) == 12


@dataclasses.dataclass(frozen=True)
class _Inner:
    width: int = 16
    readout: str = "paper"  # the "field added later" of the test below


@dataclasses.dataclass(frozen=True)
class _Experiment:
    name: str
    inner: _Inner = _Inner()


def test_resume_accepts_fields_added_with_their_defaults(tiny, optim, loop, tmp_path):
    """A run recorded before a config field existed resumes when the field keeps its default
    (the behaviour the run had), and is refused, naming the field, when it is set otherwise."""
    short = dataclasses.replace(optim, total_steps=4)
    _run(tiny, tmp_path, short, loop, config=_Experiment("a"))
    path = tmp_path / "config.json"
    rec = json.loads(path.read_text())
    del rec["experiment"]["inner"]["readout"]  # as written by the code before the field
    path.write_text(json.dumps(rec))
    changed = _Experiment("a", _Inner(readout="lk"))
    with pytest.raises(ConfigMismatchError, match=r"experiment\.inner\.readout: \(not recorded\) -> 'lk'"):
        _run(tiny, tmp_path, short, loop, config=changed)
    with pytest.raises(ConfigMismatchError, match=r"experiment\.inner\.width: 16 -> 8"):
        _run(tiny, tmp_path, short, loop, config=_Experiment("a", _Inner(width=8)))
    assert "readout" not in json.loads(path.read_text())["experiment"]["inner"]  # refused runs write nothing
    res = _run(tiny, tmp_path, short, loop, config=_Experiment("a"))
    assert res.resumed_from == 4 and res.steps_run == 0 and int(res.state.step) == 4
    assert json.loads(path.read_text())["experiment"]["inner"]["readout"] == "paper"  # rewritten in full


@dataclasses.dataclass(frozen=True)
class _Located:
    workdir: str
    width: int = 16


def test_resume_from_a_moved_workdir(tiny, optim, loop, tmp_path):
    """A run directory moved elsewhere (or restored from a snapshot into another path) resumes:
    the experiment's ``workdir`` says where the run lies, not what it runs; every other
    experiment field still has to match."""
    import shutil

    short = dataclasses.replace(optim, total_steps=4)
    first, moved = tmp_path / "first", tmp_path / "elsewhere" / "moved"
    _run(tiny, first, short, loop, config=_Located(str(first)))
    moved.parent.mkdir()
    shutil.move(first, moved)
    with pytest.raises(ConfigMismatchError, match=r"experiment\.width: 16 -> 8"):
        _run(tiny, moved, short, loop, config=_Located(str(moved), width=8))
    res = _run(tiny, moved, short, loop, config=_Located(str(moved)))
    assert res.resumed_from == 4 and res.steps_run == 0 and int(res.state.step) == 4
    assert json.loads((moved / "config.json").read_text())["experiment"]["workdir"] == str(moved)


def test_schedule_shapes():
    for decay in ("cosine", "linear"):
        cfg = OptimConfig(total_steps=100, lr=1.0, warmup_steps=10, decay=decay, final_lr_factor=0.1)
        s = make_schedule(cfg)
        assert float(s(0)) == 0.0
        np.testing.assert_allclose(float(s(5)), 0.5, rtol=1e-6)
        np.testing.assert_allclose(float(s(10)), 1.0, rtol=1e-6)
        np.testing.assert_allclose(float(s(100)), 0.1, rtol=1e-6)
        assert float(s(50)) < 1.0
    s = make_schedule(OptimConfig(total_steps=10, lr=0.5, warmup_steps=0, decay="constant"))
    assert float(s(0)) == float(s(10)) == 0.5


def test_configs_make_a_flat_command_line():
    """Stage configs embed these; tyro must turn them into plain flags (no subcommands)."""

    @dataclasses.dataclass(frozen=True)
    class StageConfig:
        optim: OptimConfig = OptimConfig(total_steps=100)
        loop: LoopConfig = LoopConfig()
        augment: AugmentConfig = AugmentConfig(crop_size=(64, 96), flow_stride=4)

    argv = [
        "--optim.lr",
        "1e-3",
        "--optim.clip-norm",
        "None",
        "--loop.no-progress",
        "--augment.crop-size",
        "32",
        "48",
        "--augment.photometric.no-enabled",
    ]
    cfg = tyro.cli(StageConfig, args=argv)
    assert cfg.optim.lr == 1e-3 and cfg.optim.clip_norm is None and not cfg.loop.progress
    assert cfg.augment.crop_size == (32, 48) and not cfg.augment.photometric.enabled
    with pytest.raises(ValueError, match="warmup_steps"):
        OptimConfig(total_steps=10, warmup_steps=20)


def test_prefetch_changes_nothing_and_keeps_errors_in_order(tiny, optim, loop, tmp_path):
    """Building batches ahead in a thread gives the same metrics and parameters, bit for bit, and a
    data error at batch_fn(5) still surfaces after exactly five completed updates."""
    runs = {d: _run(tiny, tmp_path / f"p{d}", optim, dataclasses.replace(loop, prefetch=d)) for d in (0, 3)}
    assert (tmp_path / "p0" / "metrics.jsonl").read_text() == (tmp_path / "p3" / "metrics.jsonl").read_text()
    _assert_trees_equal(runs[0].params, runs[3].params)

    def failing(step):
        if step == 5:
            raise OSError("bad file")
        return tiny.batch_fn(step)

    with pytest.raises(OSError, match="bad file"):
        _run(tiny, tmp_path / "fail", optim, dataclasses.replace(loop, prefetch=3), batch_fn=failing)
    assert [r["step"] for r in read_metrics(tmp_path / "fail")] == [1, 2, 3, 4, 5]


def test_rank_promotion_guard_reaches_the_prefetch_thread():
    """The suite's rank-promotion guard (tests/conftest.py) is process-wide: a batch function that
    broadcasts ``(3,)`` against ``(2, 3)`` raises in the prefetch thread as it would in the caller's."""

    def make(step):
        return jnp.ones(3) + jnp.ones((2, 3))

    for depth in (0, 2):
        with Prefetcher(make, 0, 3, depth=depth) as batches:
            with pytest.raises(ValueError, match="jax_numpy_rank_promotion='raise'"):
                next(iter(batches))
