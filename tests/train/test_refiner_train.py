"""Stage-2 training end to end on a tiny generated dataset (zero coarse flow stands in for the
frozen CoarseFlowNet, so the refiner alone must explain the motion)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import data_gen as dg
from kltnet_jax.models import init_refiner
from kltnet_jax.train import LoopConfig, OptimConfig, read_metrics, read_params_metadata
from kltnet_jax.train.refiner import RefinerTrainConfig, SequenceSource, make_loss_fn, train_refiner

# One xdist worker for the module: its module fixtures (the dataset, the probed training run)
# run once per worker that uses them.
pytestmark = pytest.mark.xdist_group("refiner_train")


def zero_flow(a, b):
    return np.zeros((a.shape[0] // 4, a.shape[1] // 4, 2), np.float32)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("s2data")
    dg.write_dataset(root, dg.preset("debug", sequences=2, frames=8), "debug")
    return root


def _cfg(dataset, workdir, **kw):
    base = RefinerTrainConfig(
        data=dataset,
        workdir=workdir,
        seq_len=8,
        tracks_per_sequence=16,
        sequences_per_step=2,
        min_parallax_deg=0.3,
        median_sequences=2,
        optim=OptimConfig(total_steps=2, warmup_steps=1),
        loop=LoopConfig(checkpoint_every=1, progress=False),
    )
    return dataclasses.replace(base, **kw)


def test_triangulation_gradient_reaches_offset_and_weight_heads(dataset, tmp_path):
    cfg = _cfg(dataset, tmp_path)
    src = SequenceSource(cfg, zero_flow, "zero")
    model, params = init_refiner(jax.random.key(0), cfg.model_config)
    # Nudge the zero-initialised heads so W varies across observations (else dL/dW has no
    # direction to act on beyond the global scale).
    params = jax.tree.map(lambda p: p + 0.01 * jnp.ones_like(p), params)
    batch = jax.tree.map(jnp.asarray, src.batch(0))
    loss_fn = make_loss_fn(model, cfg)
    g = jax.jit(jax.grad(lambda p: loss_fn(p, batch, None)[1]["l_tri"]))(params)["params"]
    assert float(jnp.abs(g["FlowDec_out"]["kernel"]).max()) > 0
    assert float(jnp.abs(g["ConfDec_out"]["kernel"]).max()) > 0
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(g))


@pytest.fixture(scope="module")
def probed_run(dataset, tmp_path_factory):
    """One short ``train_refiner`` run (tri_aniso) with the precision probes every 2 steps, read
    by the export test and the probe test below."""
    from kltnet_jax.eval.probes import load_probe_sequences, training_probe

    seqs = load_probe_sequences(dataset, zero_flow, sequences=2, frames=8)
    cfg = _cfg(
        dataset,
        tmp_path_factory.mktemp("probed") / "tri_aniso",
        strategy="tri_aniso",
        optim=OptimConfig(total_steps=4, warmup_steps=1, lr=3e-3),
        loop=LoopConfig(checkpoint_every=2, log_every=1, eval_every=2, progress=False),
    )
    res = train_refiner(cfg, flow_fn=zero_flow, flow_id="zero", eval_fn_for=lambda m: training_probe(m, seqs))
    return cfg, res


def test_train_refiner_exports_weights_and_metrics(probed_run):
    """Through ``train_refiner`` itself; every other strategy's export is checked on the smoke
    run's trainings (tests/experiments/test_runner.py), which trains them anyway."""
    cfg, res = probed_run
    assert res.steps_run == 4
    lines = [l for l in read_metrics(cfg.workdir) if "loss" in l]
    assert [l["step"] for l in lines] == [1, 2, 3, 4]
    assert all(np.isfinite(l["loss"]) and "l_tri" in l for l in lines)
    meta = read_params_metadata(cfg.workdir / "refiner.msgpack")
    assert meta["strategy"] == "tri_aniso" and meta["median_scale"] > 0
    assert meta["model_config"]["weights"] == "anisotropic"


def test_batches_depend_only_on_step(dataset, tmp_path):
    cfg = _cfg(dataset, tmp_path)
    a, b = SequenceSource(cfg, zero_flow, "zero"), SequenceSource(cfg, zero_flow, "zero")
    for k in ("frames", "gt", "track_mask", "R"):
        np.testing.assert_array_equal(a.batch(5)[k], b.batch(5)[k])
    assert not np.array_equal(a.batch(5)["gt"], a.batch(6)["gt"]) or len(a.indices) == 1


def test_training_probe_is_logged_every_eval_step(probed_run):
    """``eval_fn_for`` = the precision probes on a fixed batch: logged at steps 2 and 4 as
    ``eval/*``; the coarse error does not depend on the parameters (same at both), the refined
    one does (the zero-initialised heads have moved by step 4)."""
    cfg, _ = probed_run
    ev = [ln for ln in read_metrics(cfg.workdir) if "eval/one_step_refined" in ln]
    assert [ln["step"] for ln in ev] == [2, 4]
    for ln in ev:
        assert all(
            np.isfinite(ln[f"eval/{k}"])
            for k in ("identical_median", "identical_std", "one_step_coarse", "one_step_klt")
        )
    assert ev[0]["eval/one_step_coarse"] == ev[1]["eval/one_step_coarse"]
    assert ev[0]["eval/one_step_refined"] != ev[1]["eval/one_step_refined"]
    assert ev[1]["eval/identical_median"] > 0


@pytest.mark.parametrize("strategy", ["tri_aniso", "nll_aniso"])
def test_batched_unroll_equals_per_sequence(dataset, tmp_path, strategy):
    """The time-major batched recurrence computes the same loss, aux and gradients as the vmap of
    per-sequence scans (float32 sums in another order), with non-trivial heads."""
    cfg = _cfg(dataset, tmp_path, strategy=strategy)
    src = SequenceSource(cfg, zero_flow, "zero")
    model, params = init_refiner(jax.random.key(0), cfg.model_config)
    rng = np.random.default_rng(0)
    params = jax.tree.map(lambda p: p + 0.05 * jnp.asarray(rng.normal(size=p.shape), p.dtype), params)
    batch = jax.tree.map(jnp.asarray, src.batch(0))
    out = {}
    for unroll in ("batched", "per_sequence"):
        fn = make_loss_fn(model, dataclasses.replace(cfg, unroll=unroll))
        (loss, aux), g = jax.jit(jax.value_and_grad(lambda p, fn=fn: fn(p, batch, None), has_aux=True))(params)
        out[unroll] = (loss, aux, g)
    (la, aa, ga), (lb, ab, gb) = out["batched"], out["per_sequence"]
    np.testing.assert_allclose(float(la), float(lb), rtol=1e-5)
    for k in aa:
        np.testing.assert_allclose(float(aa[k]), float(ab[k]), rtol=1e-5, atol=1e-7)
    for a, b in zip(jax.tree.leaves(ga), jax.tree.leaves(gb)):
        a, b = np.asarray(a), np.asarray(b)
        assert np.abs(a - b).max() <= 1e-4 * np.abs(b).max() + 1e-7
    with pytest.raises(ValueError, match="unroll"):
        make_loss_fn(model, dataclasses.replace(cfg, unroll="diagonal"))


def test_lk_weight_gain_moves_the_median_trace_to_the_target(dataset, tmp_path):
    """``calibrate_lk_weight_gain``: with the returned gain, the median scale (= tr W) over the
    same sequences is the target; it needs the Hessian readout."""
    from kltnet_jax.models import TriPatchRefiner
    from kltnet_jax.train.refiner import calibrate_lk_weight_gain, median_scale

    cfg = _cfg(dataset, tmp_path)
    src = SequenceSource(cfg, zero_flow, "zero")
    rcfg = dataclasses.replace(cfg.model_config, lk_iterations=3, lk_template="joint", lk_weights="hessian")
    model, params = init_refiner(jax.random.key(0), rcfg)
    gain, med = calibrate_lk_weight_gain(model, params, src, 4.0, 2)
    assert med > 0 and gain == pytest.approx(4.0 / med)
    tuned = TriPatchRefiner(dataclasses.replace(rcfg, lk_weight_gain=gain))
    assert median_scale(tuned, params, src, 2, spread=True) == pytest.approx(4.0, rel=1e-4)
    with pytest.raises(ValueError, match="hessian"):
        calibrate_lk_weight_gain(TriPatchRefiner(dataclasses.replace(rcfg, lk_weights="learned")), params, src, 4.0, 2)


def test_export_checkpoint_writes_any_saved_step_as_weights(probed_run, tmp_path):
    """A checkpoint of a run directory exported on its own: the last one equals the run's final
    export (parameters and median scale), an earlier one differs, and bad requests say why."""
    from kltnet_jax.io import load_exported_params
    from kltnet_jax.train.refiner import export_checkpoint

    cfg, _ = probed_run
    final = load_exported_params(cfg.workdir / "refiner.msgpack")
    last = export_checkpoint(cfg.workdir, tmp_path / "last.msgpack", flow_fn=zero_flow, flow_id="zero")
    meta = read_params_metadata(last)
    assert meta["steps"] == 4 and meta["total_steps"] == 4
    assert meta["median_scale"] == read_params_metadata(cfg.workdir / "refiner.msgpack")["median_scale"]
    for a, b in zip(jax.tree.leaves(load_exported_params(last)), jax.tree.leaves(final)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    early = export_checkpoint(cfg.workdir, tmp_path / "early.msgpack", step=2, flow_fn=zero_flow, flow_id="zero")
    assert read_params_metadata(early)["steps"] == 2
    assert any(
        not np.array_equal(np.asarray(a), np.asarray(b))
        for a, b in zip(jax.tree.leaves(load_exported_params(early)), jax.tree.leaves(final))
    )
    with pytest.raises(ValueError, match=r"no checkpoint at step 3 \(on disk: \[2, 4\]\)"):
        export_checkpoint(cfg.workdir, tmp_path / "x.msgpack", step=3, flow_fn=zero_flow, flow_id="zero")
    with pytest.raises(FileNotFoundError, match="no config.json"):
        export_checkpoint(tmp_path, tmp_path / "x.msgpack")


def test_fine_tuning_starts_from_the_given_export(probed_run, dataset, tmp_path):
    """``init_weights``: a run at learning rate 0 exports exactly the weights it started from,
    and records them; an export of another architecture is refused naming the file."""
    from kltnet_jax.io import load_exported_params
    from kltnet_jax.models import RefinerConfig

    cfg, _ = probed_run
    start = cfg.workdir / "refiner.msgpack"
    tuned = _cfg(dataset, tmp_path / "ft", init_weights=start, optim=OptimConfig(total_steps=1, warmup_steps=0, lr=0.0))
    train_refiner(tuned, flow_fn=zero_flow, flow_id="zero")
    a, b = load_exported_params(start), load_exported_params(tmp_path / "ft" / "refiner.msgpack")
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    meta = read_params_metadata(tmp_path / "ft" / "refiner.msgpack")
    assert meta["init_weights"] == str(start) and len(meta["init_weights_sha256"]) == 64
    other = _cfg(dataset, tmp_path / "bad", init_weights=start, refiner=RefinerConfig(hidden=24))
    with pytest.raises(ValueError, match="refiner.msgpack: its parameters do not fit"):
        train_refiner(other, flow_fn=zero_flow, flow_id="zero")
