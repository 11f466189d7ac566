"""Data parallelism with JAX's own runtime: a device mesh, shardings, several processes.

The global batch (`train.batch_size`) is sharded over the mesh's `data` axis, whatever the
device count; params and optimizer state are replicated, or sharded FSDP-style along their
largest divisible axis (`parallel.fsdp`). The train step is the same `train_step` jitted with
these shardings, and its mask keys come from the global example index, so 1, 2 or 4 devices
(or processes) draw the same masks and, to float tolerance, give the same losses.

Several processes (hosts): `initialize()` calls `jax.distributed.initialize` from the config
or the usual environment (coordinator address, process count and id; SLURM is detected by
JAX itself). Each process then feeds only its rows of every global batch.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from tacmae_jax.config import ParallelConfig
from tacmae_jax.errors import TacMAEError

DATA_AXIS = "data"


def initialize(pcfg: ParallelConfig) -> None:
    """Start the multi-process runtime once (no-op for a single process)."""
    if not pcfg.distributed or jax.distributed.is_initialized():
        return
    if pcfg.cpu_collectives:  # must not touch the backend before initialize()
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    kwargs = {}
    addr = pcfg.coordinator or os.environ.get("TACMAE_COORDINATOR")
    if addr:
        kwargs["coordinator_address"] = addr
    nproc = pcfg.num_processes or int(os.environ.get("TACMAE_NUM_PROCESSES", "0"))
    if nproc:
        kwargs["num_processes"] = nproc
    pid = pcfg.process_id if pcfg.process_id >= 0 else os.environ.get("TACMAE_PROCESS_ID")
    if pid is not None:
        kwargs["process_id"] = int(pid)
    try:
        jax.distributed.initialize(**kwargs)
    except Exception as e:  # noqa: BLE001 - a wrong address or count is a user error
        raise TacMAEError(f"jax.distributed.initialize({kwargs}) failed: {e}") from e


def make_mesh(pcfg: ParallelConfig) -> Mesh:
    """A 1-D mesh over `parallel.data_devices` devices (-1: all devices of all processes)."""
    devices = jax.devices()
    n = len(devices) if pcfg.data_devices < 0 else pcfg.data_devices
    if n < 1 or n > len(devices):
        raise TacMAEError(f"parallel.data_devices: {n} asked, {len(devices)} devices present")
    return Mesh(np.asarray(devices[:n]), (DATA_AXIS,))


def batch_sharding(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P(DATA_AXIS))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def _fsdp_spec(shape: tuple[int, ...], n: int) -> P:
    """Shard the largest axis divisible by the mesh size; replicate small or odd arrays."""
    if not shape or n == 1:
        return P()
    axis = max(range(len(shape)), key=lambda a: shape[a])
    if shape[axis] % n or shape[axis] < n:
        return P()
    spec = [None] * len(shape)
    spec[axis] = DATA_AXIS
    return P(*spec)


def state_sharding(mesh: Mesh, abstract_state: Any, fsdp: bool) -> Any:
    """A sharding per leaf of the train state: replicated, or FSDP-style when asked."""
    n = mesh.shape[DATA_AXIS]

    def leaf(x):
        return NamedSharding(mesh, _fsdp_spec(tuple(x.shape), n) if fsdp else P())

    return jax.tree_util.tree_map(leaf, abstract_state)


def check_batch(batch_size: int, mesh: Mesh) -> None:
    n = mesh.shape[DATA_AXIS]
    if batch_size % n:
        raise TacMAEError(f"train.batch_size {batch_size} is not divisible by the {n} devices")
    if batch_size % jax.process_count():
        raise TacMAEError(
            f"train.batch_size {batch_size} is not divisible by {jax.process_count()} processes"
        )


def local_rows(batch_size: int) -> slice:
    """The rows of every global batch that this process feeds."""
    per = batch_size // jax.process_count()
    i = jax.process_index()
    return slice(i * per, (i + 1) * per)


def to_global(local: dict[str, np.ndarray], sharding: NamedSharding) -> dict[str, jax.Array]:
    """This process's rows -> global arrays sharded over the data axis."""
    return {
        k: jax.make_array_from_process_local_data(sharding, np.asarray(v)) for k, v in local.items()
    }


class ShardedLoader:
    """Wraps a step-pure loader: each process keeps only its rows of every global batch and
    receives them as global sharded arrays."""

    def __init__(self, loader: Any, batch_size: int, mesh: Mesh):
        check_batch(batch_size, mesh)
        self.loader, self.rows, self.sharding = loader, local_rows(batch_size), batch_sharding(mesh)

    def iterate(self, start_step: int = 0, num_steps: int | None = None) -> Iterator:
        for step, batch in self.loader.iterate(start_step, num_steps):
            local = {k: v[self.rows] for k, v in batch.items()}
            yield step, to_global(local, self.sharding)


def put_state(state: Any, shardings: Any) -> Any:
    """Place a (host or single-device) state on the mesh with the given shardings."""
    return jax.tree_util.tree_map(
        lambda x, s: jax.make_array_from_callback(x.shape, s, lambda idx: np.asarray(x)[idx]),
        jax.device_get(state),
        shardings,
    )
