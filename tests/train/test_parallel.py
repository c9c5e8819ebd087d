"""Data-parallel training: both stages on 4 forced host devices match a single-device run, the
batch really is split (each device holds a quarter of it), the parameters really moved, and bad
batch sizes fail with a clear message.  Every subprocess is killed if the test fails or times out."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from kltnet_jax.train import LoopConfig, OptimConfig, fit, read_metrics
from kltnet_jax.train._parallel import check_batch, data_mesh, initialize_distributed, shard_batch

# One xdist worker for the whole module: the module's subprocess fits (~90 s) run once, on one worker.
pytestmark = pytest.mark.xdist_group("multi_device_runs")

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def multi_device_runs(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("multi_device")
    env = dict(
        os.environ,
        XLA_FLAGS=f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=4",
        JAX_PLATFORMS="cpu",
        PYTHONPATH=str(REPO),
    )
    # subprocess.run kills the child on its timeout and on any exception while waiting (an
    # interrupt, pytest-timeout's), before re-raising.
    proc = subprocess.run(
        [sys.executable, str(Path(__file__).with_name("_multi_device_fit.py")), str(root)],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=800,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    line = next(l for l in proc.stdout.splitlines() if l.startswith("RESULT "))
    return json.loads(line[len("RESULT ") :])


@pytest.mark.parametrize("stage", ["flow", "refiner"])
def test_four_devices_match_one(multi_device_runs, stage):
    r = multi_device_runs
    assert r["device_count"] == 4
    one, four = r[f"{stage}_1"], r[f"{stage}_4"]
    assert one["param_devices"] == [1] and four["param_devices"] == [4]  # replicated on all four
    assert one["num_compiles"] == four["num_compiles"] == 1
    assert len(one["metrics"]) == len(four["metrics"]) == 3
    for m1, m4 in zip(one["metrics"], four["metrics"]):
        for k in ("loss", "grad_norm", "param_norm"):
            np.testing.assert_allclose(m4[k], m1[k], rtol=2e-4, err_msg=k)
    # The runs must differ from their initialisation, or equality would prove nothing.
    assert one["metrics"][-1]["loss"] != one["metrics"][0]["loss"]
    for p1, p4 in zip(one["params"], four["params"]):
        np.testing.assert_allclose(np.asarray(p4), np.asarray(p1), rtol=1e-3, atol=2e-5)


@pytest.mark.parametrize("stage", ["flow", "refiner"])
def test_each_device_holds_a_quarter_of_the_batch(multi_device_runs, stage):
    """What the training step received (recorded in the subprocess around the loop's own
    ``shard_batch``): every batch leaf of ``B`` rows lies on the four devices as four ``B/4``-row
    shards that tile rows ``0..B`` in order, one per device; on one device, one shard of ``B``."""
    for n in (1, 4):
        layout = multi_device_runs[f"{stage}_{n}"]["batch_layout"]
        assert layout and any(len(leaf["shape"]) for leaf in layout)
        for leaf in layout:
            shards = leaf["shards"]
            assert sorted(s["device"] for s in shards) == list(range(n)), leaf["leaf"]  # one shard per device
            if not leaf["shape"]:  # a scalar: replicated
                assert all(s["shape"] == [] for s in shards), leaf["leaf"]
                continue
            B = leaf["shape"][0]
            assert B % n == 0 and B >= n, leaf
            q = B // n
            assert all(s["shape"] == [q] + leaf["shape"][1:] for s in shards), leaf
            assert sorted(s["rows"] for s in shards) == [[k * q, (k + 1) * q] for k in range(n)], leaf


@pytest.mark.parametrize("stage", ["flow", "refiner"])
def test_parameters_moved_beyond_the_comparison_tolerance(multi_device_runs, stage):
    """Both runs start from the same parameters and move them by more than the tolerance of
    ``test_four_devices_match_one`` (``rtol=1e-3, atol=2e-5``), so its match is not just both
    runs staying at their initialisation."""
    one, four = multi_device_runs[f"{stage}_1"], multi_device_runs[f"{stage}_4"]
    flat = lambda leaves: np.concatenate([np.asarray(x, np.float64) for x in leaves])  # noqa: E731
    init = flat(one["init_params"])
    np.testing.assert_array_equal(flat(four["init_params"]), init)
    for run in (one, four):
        final = flat(run["params"])
        moved = np.abs(final - init)
        tol = 2e-5 + 1e-3 * np.abs(flat(one["params"]))
        # lr 1e-3, three Adam steps: entries with a real gradient move by ~1e-3 each.
        assert moved.max() > 5e-4, moved.max()
        assert np.mean(moved > tol) > 0.25, np.mean(moved > tol)


def test_batch_is_split_along_leading_axis():
    mesh = data_mesh()
    batch = {"x": np.zeros((4, 3), np.float32), "s": np.float32(1.0)}
    sharded = shard_batch(batch, mesh)
    assert sharded["x"].shape == (4, 3)
    assert sharded["x"].sharding.spec[0] == "data"
    assert sharded["s"].shape == ()


def test_bad_batches_fail_clearly():
    mesh = data_mesh()
    with pytest.raises(ValueError, match="same leading"):
        check_batch({"a": np.zeros((4, 1)), "b": np.zeros((3, 1))}, mesh)
    with pytest.raises(ValueError, match="num_devices must be in"):
        data_mesh(jax.device_count() + 1)


def _free_port() -> int:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def test_two_processes_match_one_device(tiny, tmp_path):
    """Two processes x two host devices through jax.distributed (gloo on CPU): one metrics file
    written once, and the same losses and parameters as a single-device run."""
    port = _free_port()
    procs, logs = [], []
    try:
        for pid in range(2):
            env = dict(
                os.environ,
                XLA_FLAGS=f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2",
                JAX_PLATFORMS="cpu",
                PYTHONPATH=str(REPO),
                JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}",
                JAX_NUM_PROCESSES="2",
                JAX_PROCESS_ID=str(pid),
            )
            # Output to files, not pipes: the processes are polled together below, and a pipe
            # nobody reads can fill up and stall its writer.
            logs.append((open(tmp_path / f"p{pid}.out", "w+"), open(tmp_path / f"p{pid}.err", "w+")))
            procs.append(
                subprocess.Popen(
                    [sys.executable, str(Path(__file__).with_name("_multi_process_fit.py")), str(tmp_path / "multi")],
                    cwd=REPO,
                    env=env,
                    stdout=logs[-1][0],
                    stderr=logs[-1][1],
                    text=True,
                )
            )
        # Until both have exited or one has failed (its peer would then wait on the coordinator
        # for minutes), at most `timeout_s`.
        timeout_s = 600
        deadline = time.monotonic() + timeout_s
        while any(p.poll() is None for p in procs) and not any(p.poll() for p in procs):
            if time.monotonic() > deadline:
                pytest.fail(f"the two training processes did not finish in {timeout_s} s")
            time.sleep(0.5)
    finally:
        # On a failure, a timeout or an interrupt: no process outlives the test.
        for p in procs:
            if p.poll() is None:
                p.kill()
            p.wait()
        for files in logs:
            for f in files:
                f.close()
    outs = []
    for pid, p in enumerate(procs):
        out, err = ((tmp_path / f"p{pid}.{ext}").read_text() for ext in ("out", "err"))
        assert p.returncode == 0, f"process {pid} exited with {p.returncode}:\n{err[-4000:]}"
        outs.append(json.loads(next(l for l in out.splitlines() if l.startswith("RESULT "))[len("RESULT ") :]))
    assert sorted(o["process"] for o in outs) == [0, 1]
    assert all(o["processes"] == 2 and o["devices"] == 4 and o["num_compiles"] == 1 for o in outs)

    ref = fit(
        tiny.loss_fn,
        tiny.init_params(),
        tiny.batch_fn,
        tmp_path / "single",
        optim=OptimConfig(total_steps=6, lr=3e-2, warmup_steps=0),
        loop=LoopConfig(seed=7, progress=False, checkpoint_every=3, num_devices=1),
    )
    multi, single = read_metrics(tmp_path / "multi"), read_metrics(tmp_path / "single")
    assert [m["step"] for m in multi] == list(range(1, 7))  # process 1 wrote nothing
    for a, b in zip(multi, single):
        np.testing.assert_allclose(a["loss"], b["loss"], rtol=1e-5)
    assert single[-1]["loss"] < single[0]["loss"]
    for o in outs:
        for got, want in zip(o["params"], jax.tree.leaves(ref.params)):
            np.testing.assert_allclose(np.asarray(got), np.asarray(want).ravel(), rtol=1e-4, atol=1e-6)


def test_initialize_distributed_is_a_no_op_when_not_launched(monkeypatch):
    for k in ("JAX_COORDINATOR_ADDRESS", "SLURM_NTASKS", "OMPI_COMM_WORLD_SIZE"):
        monkeypatch.delenv(k, raising=False)
    assert initialize_distributed() is False
    monkeypatch.setenv("JAX_COORDINATOR_ADDRESS", "127.0.0.1:1")
    monkeypatch.delenv("JAX_PROCESS_ID", raising=False)
    with pytest.raises(ValueError, match="JAX_PROCESS_ID"):
        initialize_distributed()
