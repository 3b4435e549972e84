"""Lay a run's state out over devices: the individual axis of every agent-population is sharded.

Sharding individuals (not pairs) keeps the load balanced when POET pairs are inactive (masked): every
device holds P/D individuals of every pair slot. Everything else is replicated. The step functions
are unchanged: jit follows the input shardings (GSPMD), so a sharded run computes the same values.
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

AXIS = "individuals"


def make_mesh(devices=None) -> Mesh:
    """A 1-D mesh over ``devices`` (default: every device of every process, ``jax.devices()``)."""
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.asarray(devices), (AXIS,))


def state_shardings(state, mesh: Mesh, pop_size: int, method, batched: bool = False):
    """A pytree of NamedShardings matching ``state``, a state of ``method`` (a ``methods.METHODS``
    entry, name or namespace): leaves of ``state.pop`` whose individual axis (the method's
    ``pop_axis``: 1 behind POET's pair axis, else 0) has ``pop_size`` entries (divisible by the mesh
    size) are split over the mesh; the rest replicate. ``batched``: ``state`` has a leading seed
    axis (``poetjax.seeds``)."""
    from poetjax import methods


    n = mesh.devices.size
    if pop_size % n:
        raise ValueError(f"pop_size = {pop_size} must be divisible by the number of devices {n} "
                         "to shard individuals")
    axis = methods.entry(method).pop_axis + int(batched)
    rep = NamedSharding(mesh, PartitionSpec())

    def for_pop(leaf):
        if leaf.ndim > axis and leaf.shape[axis] == pop_size:
            spec = [None] * leaf.ndim
            spec[axis] = AXIS
            return NamedSharding(mesh, PartitionSpec(*spec))
        return rep

    shardings = jax.tree.map(lambda _: rep, state)
    return shardings.replace(pop=jax.tree.map(for_pop, state.pop))


def shard_state(state, mesh: Mesh, pop_size: int, method, batched: bool = False):
    """``state`` of ``method`` placed on ``mesh`` (see ``state_shardings``); values unchanged."""
    return jax.device_put(state, state_shardings(state, mesh, pop_size, method, batched))


def shard_population(pop, mesh: Mesh, axis: int = 0):
    """A bare population pytree (leaves with the individual axis at ``axis``) split over ``mesh``."""
    def put(leaf):
        spec = [None] * leaf.ndim
        spec[axis] = AXIS
        return jax.device_put(leaf, NamedSharding(mesh, PartitionSpec(*spec)))

    return jax.tree.map(put, pop)
