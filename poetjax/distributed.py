"""Multi-process runs with ``jax.distributed``: one process per host (or per GPU), one global mesh.

``initialize`` wraps ``jax.distributed.initialize`` (explicit coordinator / process count / id, or
the SLURM / Open MPI environment it autodetects) and turns on CPU collectives so the same code also
runs as several CPU processes (tests, laptops). ``global_population`` lays a population that every
process computed identically (same key) out over the global mesh, individuals split across hosts.
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from poetjax import sharding


def initialize(coordinator: str | None = None, num_processes: int | None = None,
               process_id: int | None = None) -> None:
    """Join the distributed run. With no arguments, jax autodetects SLURM / Open MPI settings."""
    if num_processes is not None and num_processes < 1:
        raise ValueError(f"num_processes = {num_processes} must be >= 1")
    if process_id is not None and num_processes is not None and not 0 <= process_id < num_processes:
        raise ValueError(f"process_id = {process_id} must be in [0, {num_processes - 1}]")
    try:
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    except Exception:  # noqa: BLE001 - option absent on some builds; GPUs use NCCL anyway
        pass
    kwargs = {k: v for k, v in (("coordinator_address", coordinator),
                                ("num_processes", num_processes),
                                ("process_id", process_id)) if v is not None}
    jax.distributed.initialize(**kwargs)


def is_main() -> bool:
    """Whether this is process 0 (the one that writes checkpoints and metrics)."""
    return jax.process_index() == 0


def place(tree, shardings):
    """``tree`` (host values identical on every process) as global arrays laid out by the matching
    pytree of ``shardings``; each process fills only its own shards. Works with one process too."""
    def put(leaf, s):
        leaf = np.asarray(leaf)
        return jax.make_array_from_callback(leaf.shape, s, lambda idx: leaf[idx])

    return jax.tree.map(put, tree, shardings)


def global_population(pop, mesh=None, axis: int = 0):
    """A globally sharded copy of ``pop`` (identical on every process), individuals on ``axis``."""
    mesh = sharding.make_mesh() if mesh is None else mesh

    def spec(leaf):
        dims = [None] * np.ndim(leaf)
        dims[axis] = sharding.AXIS
        return NamedSharding(mesh, PartitionSpec(*dims))

    return place(pop, jax.tree.map(spec, pop))


def gather(tree):
    """Every leaf as a full numpy array on every process."""
    from jax.experimental import multihost_utils

    return jax.tree.map(np.asarray, multihost_utils.process_allgather(tree, tiled=True))
