"""The GA's selection and variation operators (docs/spec.md §4): tournaments, uniform crossover
with the complementary child, replacement and modification mutation.

Pure functions of an explicit key, any population size; ``ga.generation`` composes them with the
evaluations and survivor selection. NaN fitness counts as -inf everywhere (``clean_fitness``), so a
blown-up episode never wins a tournament or a comparison.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from poetjax import morphology, policy


def clean_fitness(fitness: jax.Array) -> jax.Array:
    """float32 fitness with NaN replaced by -inf."""
    fitness = jnp.asarray(fitness, jnp.float32)
    return jnp.where(jnp.isnan(fitness), -jnp.inf, fitness)


def sample_distinct(key: jax.Array, pop_size: int, n: int, size: int) -> jax.Array:
    """(n, size) int32: n uniformly random subsets of ``size`` distinct indices in [0, pop_size).

    The members of a subset are the positions of the ``size`` largest of ``pop_size`` random 32-bit
    integers (ties, which are rare, only bias the choice very slightly; members stay distinct).
    """
    if not 1 <= size <= pop_size:
        raise ValueError(f"subset size = {size} must be in [1, {pop_size}]")
    bits = jax.random.bits(key, (n, pop_size), jnp.uint32)
    return jax.lax.top_k(bits, size)[1].astype(jnp.int32)


def tournament(key: jax.Array, fitness: jax.Array, n: int, size: int) -> jax.Array:
    """Indices (n,) int32 of the winners of ``n`` independent tournaments.

    Each tournament draws ``size`` *distinct* members uniformly (without replacement within a
    tournament; tournaments are independent, so one individual can win several); the winner is the
    member with the highest fitness (NaN counts as -inf; a tie goes to a uniformly random one of the
    tied members, since members come in random order).
    """
    fitness = clean_fitness(fitness)
    members = sample_distinct(key, fitness.shape[0], n, size)
    best = jnp.argmax(fitness[members], axis=1)
    return jnp.take_along_axis(members, best[:, None], axis=1)[:, 0]


def crossover(key: jax.Array, parents_a, parents_b):
    """Uniform crossover per gene (each weight and each leg value), pairwise over the leading axis
    of two ``ga.Population``s (weights (n, 2720), legs (n, 8), fitness (n,)).

    Child 1 takes each gene from parent a or b with probability 1/2; child 2 gets exactly the other
    parent's gene. Children are not evaluated (fitness -inf).
    """
    k_w, k_l = jax.random.split(key)
    m_w = jax.random.bernoulli(k_w, 0.5, parents_a.weights.shape)
    m_l = jax.random.bernoulli(k_l, 0.5, parents_a.legs.shape)
    unevaluated = jnp.full_like(parents_a.fitness, -jnp.inf, dtype=jnp.float32)
    c1 = parents_a.replace(weights=jnp.where(m_w, parents_a.weights, parents_b.weights),
                           legs=jnp.where(m_l, parents_a.legs, parents_b.legs), fitness=unevaluated)
    c2 = parents_a.replace(weights=jnp.where(m_w, parents_b.weights, parents_a.weights),
                           legs=jnp.where(m_l, parents_b.legs, parents_a.legs), fitness=unevaluated)
    return c1, c2


def mutate(key: jax.Array, weights: jax.Array, legs: jax.Array, cfg) -> tuple[jax.Array, jax.Array]:
    """Replacement then modification mutation, then clipping; any leading shape.

    Replacement: each gene independently with p = ``replace_rate`` is redrawn as at initialisation
    (weights U(-b, b) with b = ``init_bound``, legs uniform in bounds). Modification: then each gene independently with
    p = ``modify_rate`` gets an offset U(-x, x) added (x = ``weight_offset`` for weights,
    ``leg_offset_frac * (HIGH - LOW)`` per leg gene). Weights are clipped to [-30, 30], legs to bounds.
    ``cfg``: a ``ga.GAConfig`` (its rates, offsets and init bound).
    """
    ks = jax.random.split(key, 8)
    low, high = jnp.asarray(morphology.LOW), jnp.asarray(morphology.HIGH)
    weights = jnp.asarray(weights, jnp.float32)
    legs = jnp.asarray(legs, jnp.float32)

    # replacement: redraw as at initialisation
    b = cfg.init_bound
    redraw_w = jax.random.uniform(ks[1], weights.shape, jnp.float32, -b, b)
    weights = jnp.where(jax.random.bernoulli(ks[0], cfg.replace_rate, weights.shape), redraw_w, weights)
    redraw_l = jax.random.uniform(ks[3], legs.shape, jnp.float32, low, high)
    legs = jnp.where(jax.random.bernoulli(ks[2], cfg.replace_rate, legs.shape), redraw_l, legs)

    # modification: add U(-x, x)
    off_w = jax.random.uniform(ks[5], weights.shape, jnp.float32, -1.0, 1.0) * cfg.weight_offset
    weights = jnp.where(jax.random.bernoulli(ks[4], cfg.modify_rate, weights.shape), weights + off_w,
                        weights)
    off_l = jax.random.uniform(ks[7], legs.shape, jnp.float32, -1.0, 1.0) * jnp.asarray(cfg.leg_offset)
    legs = jnp.where(jax.random.bernoulli(ks[6], cfg.modify_rate, legs.shape), legs + off_l, legs)

    return (jnp.clip(weights, -policy.WEIGHT_BOUND, policy.WEIGHT_BOUND),
            jnp.clip(legs, low, high))
