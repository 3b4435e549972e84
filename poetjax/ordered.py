"""Float reductions in a fixed order, so a value is the same bits however XLA lays the work out.

XLA may reduce an axis in a different order when the same function is vmapped over seeds or its
inputs are sharded, which changes float32 round-off; where a reduced value steers the run (crowding
distances, novelty, 4-rollout fitness) or is logged, that would break "a batched / sharded seed is
bit-identical to the seed run alone". Pairwise halving with elementwise adds fixes the order.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def ordered_sum(x: jax.Array, axis: int | None = -1) -> jax.Array:
    """Sum of ``x`` over ``axis`` (None: every entry) by pairwise halving; shape of x without axis."""
    x = jnp.asarray(x)
    if axis is None:
        x, axis = x.reshape(-1), 0
    x = jnp.moveaxis(x, axis, -1)
    if x.shape[-1] == 0:
        return jnp.zeros(x.shape[:-1], x.dtype)
    while x.shape[-1] > 1:
        if x.shape[-1] % 2:
            x = jnp.concatenate([x, jnp.zeros(x.shape[:-1] + (1,), x.dtype)], axis=-1)
        x = x[..., 0::2] + x[..., 1::2]
    return x[..., 0]


def ordered_mean(x: jax.Array, axis: int | None = -1) -> jax.Array:
    """Mean of ``x`` over ``axis`` (None: every entry), in the order of ``ordered_sum``."""
    x = jnp.asarray(x)
    n = x.size if axis is None else x.shape[axis]
    return ordered_sum(x, axis) / n
