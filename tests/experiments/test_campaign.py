"""experiments.campaign: a run snapshotted, its machine lost, restored elsewhere, resumes bit for bit."""

from __future__ import annotations

import json
import shutil

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.campaign import main, read_manifest, restore, snapshot
from kltnet_jax.train import LoopConfig, OptimConfig, RunCheckpoints, fit


class _Mlp(nn.Module):
    @nn.compact
    def __call__(self, x):
        return nn.Dense(1)(jnp.tanh(nn.Dense(8)(x)))[..., 0]


def _batch(step):
    rng = np.random.default_rng((5, step))
    x = rng.normal(size=(16, 3)).astype(np.float32)
    return {"x": x, "y": np.sin(x @ np.array([1.0, -0.5, 0.25], np.float32))}


def _loss(params, batch, key):
    x = batch["x"] + 0.01 * jax.random.normal(key, batch["x"].shape)  # the per-step key matters
    return jnp.mean((_Mlp().apply({"params": params}, x) - batch["y"]) ** 2), {}


_OPTIM = OptimConfig(total_steps=12, lr=1e-2, warmup_steps=2)
_LOOP = LoopConfig(seed=3, checkpoint_every=4, keep_checkpoints=2, progress=False)


def _fit(workdir, batch_fn=_batch):
    params = _Mlp().init(jax.random.key(0), jnp.zeros((1, 3)))["params"]
    return fit(
        _loss, params, batch_fn, workdir, optim=_OPTIM, loop=_LOOP, config={"campaign": "test", "workdir": str(workdir)}
    )


def _stopped_run(workdir):
    """A run whose machine went away after step 9 (checkpoint 8 on disk)."""

    def dying(step):
        if step == 9:
            raise RuntimeError("machine shut down")
        return _batch(step)

    with pytest.raises(RuntimeError, match="machine shut down"):
        _fit(workdir, dying)


def test_snapshot_survives_the_lost_run_directory_and_resumes_exactly(tmp_path):
    ref = _fit(tmp_path / "ref")
    _stopped_run(tmp_path / "run")
    assert snapshot(tmp_path / "run", tmp_path / "tracked" / "state") == 8
    shutil.rmtree(tmp_path / "run")  # the machine, and the untracked run directory with it
    assert restore(tmp_path / "tracked" / "state", tmp_path / "run") == 8
    res = _fit(tmp_path / "run")
    assert res.resumed_from == 8 and res.steps_run == 4
    assert (tmp_path / "run" / "metrics.jsonl").read_text() == (tmp_path / "ref" / "metrics.jsonl").read_text()
    for a, b in zip(jax.tree.leaves(res.params), jax.tree.leaves(ref.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # Only the latest checkpoint travels; the snapshot is replaced as a whole by a later one.
    manifest = read_manifest(tmp_path / "tracked" / "state")
    assert {rel.split("/")[1] for rel in manifest["files"] if rel.startswith("checkpoints/")} == {"8"}
    assert snapshot(tmp_path / "run", tmp_path / "tracked" / "state") == 12
    assert read_manifest(tmp_path / "tracked" / "state")["step"] == 12
    assert not any((tmp_path / "tracked" / "state" / "checkpoints").glob("8"))


def test_restore_keeps_newer_state_refuses_other_experiments_and_damage(tmp_path):
    _stopped_run(tmp_path / "run")
    snapshot(tmp_path / "run", tmp_path / "snap")
    # A run directory that already went further keeps its own state.
    _fit(tmp_path / "run")
    assert restore(tmp_path / "snap", tmp_path / "run") == 12
    with RunCheckpoints(tmp_path / "run", read_only=True) as ck:
        assert ck.latest_step() == 12
    # Another experiment's run directory is not overwritten.
    other = tmp_path / "other"
    other.mkdir()
    (other / "config.json").write_text(json.dumps({"experiment": {"campaign": "another"}}))
    with pytest.raises(ValueError, match="another experiment"):
        restore(tmp_path / "snap", other)
    # The same experiment recorded at another workdir (a moved run directory) is restored into.
    moved = tmp_path / "moved"
    moved.mkdir()
    rec = json.loads((tmp_path / "snap" / "config.json").read_text())
    (moved / "config.json").write_text(json.dumps({**rec, "experiment": {**rec["experiment"], "workdir": "elsewhere"}}))
    assert restore(tmp_path / "snap", moved) == 8
    # A damaged file is named, and nothing is restored.
    victim = next(p for p in sorted((tmp_path / "snap" / "checkpoints").rglob("*")) if p.is_file())
    victim.write_bytes(victim.read_bytes() + b"\0")
    with pytest.raises(ValueError, match=victim.name):
        restore(tmp_path / "snap", tmp_path / "fresh")
    assert not (tmp_path / "fresh").exists()
    with pytest.raises(FileNotFoundError, match="no checkpoints"):
        snapshot(other, tmp_path / "snap2")


def test_command_line(tmp_path, capsys):
    _stopped_run(tmp_path / "run")
    main(["snapshot", str(tmp_path / "run"), str(tmp_path / "snap")])
    main(["restore", str(tmp_path / "snap"), str(tmp_path / "copy")])
    out = capsys.readouterr().out
    assert "snapshot of step 8" in out and "resumes from step 8" in out
    assert (tmp_path / "copy" / "checkpoints" / "8").is_dir()
