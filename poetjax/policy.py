"""The controller: a 24-40-40-4 network, identity activations, no biases (docs/spec.md §4).

Weights are one flat (2720,) float32 vector so a population is a (P, 2720) array.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from poetjax.layout import (ACT_DIM, HIDDEN, LAYER_SIZES, NUM_WEIGHTS, OBS_DIM,  # noqa: F401
                            SHAPES, unflatten)

WEIGHT_BOUND = 30.0  # weights are clipped to [-30, 30] after mutation
INIT_BOUND = 1.0  # weights are initialised U(-1, 1)


def init(key: jax.Array, n: int | None = None, bound: float = INIT_BOUND) -> jax.Array:
    """Initial weights U(-bound, bound) (the paper's U(-1, 1) by default): shape (2720,) or (n, 2720)."""
    shape = (NUM_WEIGHTS,) if n is None else (n, NUM_WEIGHTS)
    return jax.random.uniform(key, shape, jnp.float32, -bound, bound)


def apply(weights, obs: jax.Array) -> jax.Array:
    """Action (4,) for observation (24,) with flat weights (2720,), or with their ``unflatten``ed
    matrices (a loop over env steps splits them once, not every step). Actions are not squashed."""
    h = obs
    for w in (weights if isinstance(weights, tuple) else unflatten(weights)):
        h = h @ w
    return h
