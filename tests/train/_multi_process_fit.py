"""One process of the multi-process test (test_parallel.py launches two, each with two forced host
devices): joins the run through ``initialize_distributed`` and fits the tiny problem."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from kltnet_jax.train import initialize_distributed

assert initialize_distributed()

import jax  # noqa: E402

jax.config.update("jax_numpy_rank_promotion", "raise")  # the suite's guard (tests/conftest.py), process-wide

from kltnet_jax.train import LoopConfig, OptimConfig, fit  # noqa: E402
from tests.train.conftest import TinyProblem  # noqa: E402

tp = TinyProblem()
res = fit(
    tp.loss_fn,
    tp.init_params(),
    tp.batch_fn,
    Path(sys.argv[1]),
    optim=OptimConfig(total_steps=6, lr=3e-2, warmup_steps=0),
    loop=LoopConfig(seed=7, progress=False, checkpoint_every=3),
)
leaves = [jax.experimental.multihost_utils.process_allgather(x, tiled=True) for x in jax.tree.leaves(res.params)]
print(
    "RESULT "
    + json.dumps(
        {
            "process": jax.process_index(),
            "processes": jax.process_count(),
            "devices": jax.device_count(),
            "num_compiles": res.num_compiles,
            "params": [x.ravel().tolist() for x in leaves],
        }
    ),
    flush=True,
)
