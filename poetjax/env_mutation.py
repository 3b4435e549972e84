"""Environment mutation: the POET genome's operator (docs/spec.md §3) and RRI hardening (§6).

Five features mutate, each independently with probability 0.2 per attempt:

=============  ====================  =====================================  ========================
feature        first appearance      mutation step (feature present)        bounds (lo / hi entry)
=============  ====================  =====================================  ========================
roughness      (0, see below)        ``+U(-0.6, 0.6)``                      [0, 10]
pit gap        [0.1, 0.8]            each bound ``+-0.4`` (sign 1/2 each)   [0.1, 10] / [0.8, 10]
stump height   [0.1, 0.4]            each bound ``+-0.2``                   [0.1, 5] / [0.4, 5]
stair height   [0.1, 0.4] + 2 steps  each bound ``+-0.2``                   [0.1, 5] / [0.4, 5]
stair steps    2 + [0.1, 0.4]        ``+-1``                                [2, 9]
=============  ====================  =====================================  ========================

Decisions (documented here, tested in ``tests/test_env_mutation.py``):

* Range features (pit, stump, stair height): both bounds move by a fixed-magnitude step with an
  independent random sign, each entry is clipped to its own bounds, then the pair is sorted (as the
  paper's code: clip, then swap if ``lo > hi``). Clip-then-sort keeps both entries inside their
  bounds. The paper's code sorts only some features; poetjax sorts all three (``EnvParams`` requires
  ``lo <= hi``).
* Stair height and stair steps are two features sharing one presence flag: if stairs are absent and
  either (or both) is drawn, stairs appear once at their first-appearance values
  ([0.1, 0.4], 2 steps) and no further step is applied to them in that attempt.
* Roughness has no first-appearance value in the table because every POET environment descends from
  the flat root, which has roughness present at 0. An environment with roughness absent (only RRI's
  hand-made environments) is treated as roughness 0: a roughness mutation makes it present and
  applies the step to 0.
* "A mutation that changes nothing is retried": an attempt counts as a change when the 8-entry
  ``terrain.feature_vector`` differs (exactly) from the parent's. That vector determines both the
  terrain and the novelty (absent roughness and roughness 0 give the same terrain, so making
  roughness present at 0 is not a change). Retries are a ``lax.while_loop`` with at most
  ``MAX_TRIES`` attempts, each with a fresh key (jittable, vmappable; a batch runs until its slowest
  member is done; typically 1-3 attempts). Every attempt changes the parent with probability
  >= 0.1 (roughness alone can always move), so running out of attempts has probability
  < 0.9**256 ~ 2e-12 in the very worst case (~ 0.37**256 for the flat root); if it ever happens
  the last (unchanged) attempt is returned.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from poetjax import terrain
from poetjax.terrain import EnvParams

FEATURES = ("roughness", "pit_gap", "stump_height", "stair_height", "stair_steps")
ROUGHNESS, PIT, STUMP, STAIR_HEIGHT, STAIR_STEPS = range(5)

MUTATION_PROB = 0.2
ROUGHNESS_STEP = 0.6  # U(-0.6, 0.6) (hardening: U(0, 0.6))
PIT_STEP = 0.4
STUMP_STEP = 0.2
STAIR_STEP = 0.2
STEPS_STEP = 1
MAX_TRIES = 256


def _f32(x):
    return jnp.asarray(x, jnp.float32)


def _range_step(signs: jax.Array, value: jax.Array, step: float, bounds) -> jax.Array:
    """Move both entries of a (2,) range by ``signs * step``, clip each to its bounds, sort."""
    moved = value + signs.astype(jnp.float32) * step
    lo = jnp.clip(moved[0], bounds[0][0], bounds[0][1])
    hi = jnp.clip(moved[1], bounds[1][0], bounds[1][1])
    return jnp.stack([jnp.minimum(lo, hi), jnp.maximum(lo, hi)]).astype(jnp.float32)


def _signs(key: jax.Array, shape=(2,)) -> jax.Array:
    return jnp.where(jax.random.bernoulli(key, 0.5, shape), 1, -1).astype(jnp.int32)


def _mutate_once(key: jax.Array, params: EnvParams) -> EnvParams:
    """One mutation attempt (may change nothing). Unbatched ``params``; see the module docstring."""
    k_sel, k_r, k_pit, k_stump, k_stair, k_steps = jax.random.split(key, 6)
    sel = jax.random.uniform(k_sel, (5,)) < MUTATION_PROB

    # roughness (absent counts as 0)
    r0 = jnp.where(params.has_roughness, params.roughness, 0.0)
    r_new = jnp.clip(r0 + jax.random.uniform(k_r, (), jnp.float32, -ROUGHNESS_STEP, ROUGHNESS_STEP),
                     *terrain.ROUGHNESS_BOUNDS)
    roughness = jnp.where(sel[ROUGHNESS], r_new, params.roughness)
    has_roughness = params.has_roughness | sel[ROUGHNESS]

    def range_feature(k, has, value, first, step, bounds, selected):
        stepped = _range_step(_signs(k), value, step, bounds)
        new = jnp.where(has, stepped, _f32(first))
        return jnp.where(selected, new, value), has | selected

    pit_gap, has_pit = range_feature(k_pit, params.has_pit, params.pit_gap, terrain.PIT_FIRST,
                                     PIT_STEP, terrain.PIT_BOUNDS, sel[PIT])
    stump, has_stump = range_feature(k_stump, params.has_stump, params.stump_height,
                                     terrain.STUMP_FIRST, STUMP_STEP, terrain.STUMP_BOUNDS, sel[STUMP])

    # stairs: height and steps are separate features sharing one presence flag
    stairs_selected = sel[STAIR_HEIGHT] | sel[STAIR_STEPS]
    appear = stairs_selected & ~params.has_stair
    h_step = _range_step(_signs(k_stair), params.stair_height, STAIR_STEP, terrain.STAIR_BOUNDS)
    stair_height = jnp.where(appear, _f32(terrain.STAIR_FIRST),
                             jnp.where(params.has_stair & sel[STAIR_HEIGHT], h_step,
                                       params.stair_height))
    s_step = jnp.clip(params.stair_steps + _signs(k_steps, ()), *terrain.STAIR_STEPS_BOUNDS)
    stair_steps = jnp.where(appear, jnp.int32(terrain.STAIR_STEPS_FIRST),
                            jnp.where(params.has_stair & sel[STAIR_STEPS], s_step,
                                      params.stair_steps)).astype(jnp.int32)
    has_stair = params.has_stair | stairs_selected

    return EnvParams(roughness=roughness.astype(jnp.float32), pit_gap=pit_gap,
                     stump_height=stump, stair_height=stair_height, stair_steps=stair_steps,
                     has_roughness=has_roughness, has_pit=has_pit, has_stump=has_stump,
                     has_stair=has_stair)


def changed(a: EnvParams, b: EnvParams) -> jax.Array:
    """() bool: whether two (unbatched) environments differ in their feature vectors (exactly)."""
    return jnp.any(terrain.feature_vector(a) != terrain.feature_vector(b))


def mutate(key: jax.Array, params: EnvParams) -> EnvParams:
    """A mutated child of one (unbatched) environment; always differs from ``params``.

    Each of the five features mutates independently with p = 0.2; an attempt that changes nothing
    is retried with a fresh key (at most ``MAX_TRIES`` attempts). Deterministic per key; jittable
    and vmappable (``jax.vmap(mutate)(keys (N, 2), batched_params)``).
    """

    def cond(carry):
        i, _, _, done = carry
        return (~done) & (i < MAX_TRIES)

    def body(carry):
        i, k, _, _ = carry
        k, sub = jax.random.split(k)
        cand = _mutate_once(sub, params)
        return i + 1, k, cand, changed(cand, params)

    init = (jnp.int32(0), key, params, jnp.bool_(False))
    return jax.lax.while_loop(cond, body, init)[2]


def harden(key: jax.Array, params: EnvParams, feature) -> EnvParams:
    """One upward mutation step of one feature (RRI, docs/spec.md §6); ``feature`` may be traced.

    ``feature`` is ``ROUGHNESS`` (``+U(0, 0.6)``), ``PIT`` (both bounds +0.4), ``STUMP`` (both
    +0.2), ``STAIR_HEIGHT`` (both +0.2) or ``STAIR_STEPS`` (+1), clipped to the bounds (so at the top
    of its range a feature stays put). An absent feature appears at its first-appearance value
    instead (roughness: absent counts as 0). Other features are untouched. Unbatched ``params``.
    """
    up = jnp.ones((2,), jnp.int32)

    def rough(p):
        r0 = jnp.where(p.has_roughness, p.roughness, 0.0)
        r = jnp.clip(r0 + jax.random.uniform(key, (), jnp.float32, 0.0, ROUGHNESS_STEP),
                     *terrain.ROUGHNESS_BOUNDS)
        return p.replace(roughness=r.astype(jnp.float32), has_roughness=jnp.bool_(True))

    def pit(p):
        v = jnp.where(p.has_pit, _range_step(up, p.pit_gap, PIT_STEP, terrain.PIT_BOUNDS),
                      _f32(terrain.PIT_FIRST))
        return p.replace(pit_gap=v, has_pit=jnp.bool_(True))

    def stump(p):
        v = jnp.where(p.has_stump,
                      _range_step(up, p.stump_height, STUMP_STEP, terrain.STUMP_BOUNDS),
                      _f32(terrain.STUMP_FIRST))
        return p.replace(stump_height=v, has_stump=jnp.bool_(True))

    def _stairs_first(p):
        return p.replace(stair_height=_f32(terrain.STAIR_FIRST),
                         stair_steps=jnp.int32(terrain.STAIR_STEPS_FIRST), has_stair=jnp.bool_(True))

    def stair_height(p):
        v = _range_step(up, p.stair_height, STAIR_STEP, terrain.STAIR_BOUNDS)
        return jax.tree.map(lambda a, b: jnp.where(p.has_stair, a, b),
                            p.replace(stair_height=v), _stairs_first(p))

    def stair_steps(p):
        v = jnp.clip(p.stair_steps + 1, *terrain.STAIR_STEPS_BOUNDS).astype(jnp.int32)
        return jax.tree.map(lambda a, b: jnp.where(p.has_stair, a, b),
                            p.replace(stair_steps=v), _stairs_first(p))

    index = jnp.clip(jnp.asarray(feature, jnp.int32), 0, 4)
    return jax.lax.switch(index, (rough, pit, stump, stair_height, stair_steps), params)
