"""Environment novelty against a fixed-capacity archive (docs/spec.md §5, paper §2.1).

Vectors are ``terrain.feature_vector`` outputs: ``[roughness, pit lo, pit hi, stump lo, stump hi,
stair lo, stair hi, stair steps]`` with absent features as 0, unnormalised. The archive is a
``(C, 8)`` array with a ``(C,)`` bool mask of the rows in use, so it can grow inside jit.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from poetjax.ordered import ordered_sum

DEFAULT_K = 5
SAME_ATOL = 1e-4  # two environments are "identical" when every feature differs by at most this


def distances(vec: jax.Array, archive: jax.Array) -> jax.Array:
    """Euclidean distances (C,) from ``vec`` (8,) to every archive row (C, 8)."""
    d = jnp.asarray(archive, jnp.float32) - jnp.asarray(vec, jnp.float32)
    return jnp.sqrt(ordered_sum(d * d, -1))


def novelty(vec: jax.Array, archive: jax.Array, mask: jax.Array, k: int = DEFAULT_K) -> jax.Array:
    """Novelty () float32: mean Euclidean distance from ``vec`` (8,) to its ``k`` nearest archived rows.

    Only rows with ``mask`` (C,) set count. With fewer than ``k`` rows present the mean is over those
    present (as the paper's code); an empty archive gives 0. ``k`` is static.
    """
    d = jnp.where(mask, distances(vec, archive), jnp.inf)
    kk = min(int(k), d.shape[0])
    nearest = -jax.lax.top_k(-d, kk)[0]  # (kk,) ascending; +inf where masked
    present = jnp.isfinite(nearest)
    n = present.sum()
    total = ordered_sum(jnp.where(present, nearest, 0.0))
    return jnp.where(n > 0, total / jnp.maximum(n, 1), 0.0).astype(jnp.float32)


def in_archive(vec: jax.Array, archive: jax.Array, mask: jax.Array,
               atol: float = SAME_ATOL) -> jax.Array:
    """() bool: whether a masked archive row equals ``vec`` (8,) up to ``atol`` per feature.

    The tolerance absorbs float32 round-off (e.g. a stump bound stepped +0.2 then -0.2), so the
    same environment reached by two mutation paths is recognised as identical.
    """
    same = jnp.all(jnp.abs(jnp.asarray(archive, jnp.float32) - jnp.asarray(vec, jnp.float32))
                   <= atol, axis=-1)
    return jnp.any(same & mask)
