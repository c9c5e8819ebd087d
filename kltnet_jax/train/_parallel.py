"""Data parallelism for ``fit``: a 1-D device mesh, replicated training state, batches split along
their leading axis.

One code path for every launch: on a single device the mesh has one entry and the shardings are
trivial.  Under ``jax.distributed`` (several processes, one per host), every process builds the
same global batch from ``batch_fn(step)`` (it is a deterministic function of the step) and hands
its own contiguous block of rows to ``jax.make_array_from_process_local_data``; XLA's partitioner
then turns the batch mean of the loss into an all-reduce of the gradients.
"""

from __future__ import annotations

import os
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

DATA_AXIS = "data"


def initialize_distributed() -> bool:
    """Join a multi-process run if this process was launched as one; returns whether it is.

    Must run before anything touches a JAX device.  Recognised launches: the variables
    ``JAX_COORDINATOR_ADDRESS`` (host:port of process 0), ``JAX_NUM_PROCESSES`` and
    ``JAX_PROCESS_ID`` set by hand, or a SLURM / Open MPI job with more than one task (JAX's own
    cluster detection).  Anything else is a single-process run and nothing happens.
    """
    env = os.environ
    addr = env.get("JAX_COORDINATOR_ADDRESS")
    tasks = max(int(env.get("SLURM_NTASKS", "1") or 1), int(env.get("OMPI_COMM_WORLD_SIZE", "1") or 1))
    if addr is None and tasks <= 1:
        return False
    if addr is not None:
        missing = [k for k in ("JAX_NUM_PROCESSES", "JAX_PROCESS_ID") if k not in env]
        if missing:
            raise ValueError(f"JAX_COORDINATOR_ADDRESS is set but {missing} are not")
    # CPU processes need a collectives backend for cross-process all-reduces (GPUs use NCCL).
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    if addr is not None:
        jax.distributed.initialize(addr, int(env["JAX_NUM_PROCESSES"]), int(env["JAX_PROCESS_ID"]))
    else:
        jax.distributed.initialize()
    return True


def is_primary() -> bool:
    """Process 0 of the run: the one that writes logs and exported files."""
    return jax.process_index() == 0


def data_mesh(num_devices: int | None = None) -> Mesh:
    """A 1-D mesh over the first ``num_devices`` devices (None: all, across all processes)."""
    devices = jax.devices()
    if num_devices is not None:
        if num_devices < 1 or num_devices > len(devices):
            raise ValueError(f"num_devices must be in [1, {len(devices)}] (visible devices), got {num_devices}")
        if jax.process_count() > 1 and num_devices != len(devices):
            raise ValueError("a multi-process run must use every device (num_devices=None)")
        devices = devices[:num_devices]
    return Mesh(np.asarray(devices), (DATA_AXIS,))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def batch_sharding(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec(DATA_AXIS))


def _is_key(x) -> bool:
    return hasattr(x, "dtype") and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def replicate(tree, mesh: Mesh):
    """Place every leaf of ``tree`` (identical in all processes) on all devices of ``mesh``."""
    sharding = replicated(mesh)
    if jax.process_count() == 1:
        return jax.device_put(tree, sharding)

    def put(x):
        if isinstance(x, jax.Array) and x.sharding == sharding:
            return x
        if _is_key(x):
            impl = jax.random.key_impl(x)
            return jax.random.wrap_key_data(put(jax.random.key_data(x)), impl=impl)
        host = np.asarray(x)
        return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])

    return jax.tree.map(put, tree)


def check_batch(batch, mesh: Mesh) -> int:
    """The batch size shared by all non-scalar leaves; it must split evenly across the mesh."""
    sizes = {np.shape(x)[0] for x in jax.tree.leaves(batch) if np.ndim(x)}
    if len(sizes) != 1:
        raise ValueError(
            "every non-scalar leaf of a batch needs the same leading (batch) axis to be split across "
            f"devices; got leading sizes {sorted(sizes)}"
        )
    (size,) = sizes
    if size % mesh.size:
        raise ValueError(
            f"the batch size {size} does not split across {mesh.size} devices; use a multiple of "
            f"{mesh.size} or LoopConfig(num_devices=...)"
        )
    return size


def shard_batch(batch, mesh: Mesh) -> Any:
    """Split the global ``batch`` (host arrays, the same in every process) along axis 0; scalar
    leaves are replicated."""
    size = check_batch(batch, mesh)
    split = batch_sharding(mesh)
    n_proc = jax.process_count()
    rows = size // n_proc
    lo = jax.process_index() * rows

    def put(x):
        x = np.asarray(x)
        if x.ndim == 0:
            return replicate(x, mesh)
        if n_proc == 1:
            return jax.device_put(x, split)
        return jax.make_array_from_process_local_data(split, x[lo : lo + rows], x.shape)

    return jax.tree.map(put, batch)
