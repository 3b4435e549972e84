"""Fixed-capacity rows of pytrees: POET's pair slots and archive rows never change shape.

Row helpers over pytrees whose leaves share leading axes (``take``, ``put``, ``where``,
``broadcast``; ``compact`` / ``expand``: compute on the active slots only, see ``generation.capacity``) and the padding values of unused rows (``pad_env``, ``pad_population``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from poetjax import ga, optimizers
from poetjax.ga import GAConfig
from poetjax.terrain import EnvParams


def where(mask: jax.Array, a, b):
    """Leaf-wise ``where`` of two pytrees whose leaves have ``mask``'s shape as leading axes."""
    def sel(x, y):
        return jnp.where(mask.reshape(mask.shape + (1,) * (x.ndim - mask.ndim)), x, y)
    return jax.tree.map(sel, a, b)


def take(tree, idx):
    """Row ``idx`` of every leaf."""
    return jax.tree.map(lambda x: x[idx], tree)


def put(tree, idx, value, do=True):
    """Set row ``idx`` of every leaf to ``value``'s leaf where ``do`` (a no-op otherwise)."""
    return jax.tree.map(lambda x, v: x.at[idx].set(jnp.where(do, jnp.asarray(v, x.dtype), x[idx])),
                        tree, value)


def compact(mask: jax.Array, capacity: int) -> jax.Array:
    """(capacity,) int32 slot indices, the ``True`` slots of ``mask`` (M,) first in slot order;
    ``arange(M)`` when ``capacity`` is M. Every True slot is included iff capacity >= mask.sum()."""
    m = mask.shape[0]
    if capacity >= m:
        return jnp.arange(m, dtype=jnp.int32)
    return jnp.argsort(~mask, stable=True)[:capacity].astype(jnp.int32)


def expand(part, idx: jax.Array, m: int, fill=0):
    """Rows ``part`` [len(idx)] placed at slots ``idx`` of an [m] pytree filled with ``fill``."""
    return jax.tree.map(lambda x: jnp.full((m,) + x.shape[1:], fill, x.dtype).at[idx].set(x), part)


def broadcast(tree, n: int):
    """``n`` copies of ``tree`` stacked on a new leading axis of every leaf."""
    return jax.tree.map(lambda x: jnp.broadcast_to(jnp.asarray(x), (n,) + jnp.shape(x)), tree)


def pad_env() -> EnvParams:
    """The padding environment of unused slots: all values 0, every presence flag False."""
    z2 = jnp.zeros((2,), jnp.float32)
    f = jnp.bool_(False)
    return EnvParams(roughness=jnp.float32(0.0), pit_gap=z2, stump_height=z2, stair_height=z2,
                     stair_steps=jnp.int32(0), has_roughness=f, has_pit=f, has_stump=f, has_stair=f)


def pad_population(gcfg: GAConfig) -> ga.Population:
    """The padding population of unused slots: all-zero weights, default legs, fitness -inf
    (``optimizers.GA.pad``; ES: ``es.pad``)."""
    return optimizers.GA.pad(gcfg)
