"""Property tests (hypothesis) for the GA operators, crowding, environment mutation and novelty:
bounds, shapes, determinism and invariants over random inputs. Kept fast: fixed shapes so every
jitted function compiles once, few examples, no deadline (the first example pays compilation)."""

from __future__ import annotations

import functools

import chex
import hypothesis.extra.numpy as hnp
import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import HealthCheck, given, settings

from poetjax import env_mutation, ga, morphology, novelty, policy, terrain, variation

P = 8
NW = policy.NUM_WEIGHTS
FAST = settings(max_examples=20, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
LOW, HIGH = morphology.LOW, morphology.HIGH

seeds = st.integers(0, 2**31 - 1)
fitness_values = st.one_of(st.floats(-1e3, 1e3, width=32), st.sampled_from(
    [np.nan, -np.inf, np.inf, 0.0, 1.0]))  # ties and non-finite values on purpose
fitness_arrays = hnp.arrays(np.float32, (P,), elements=fitness_values)
tie_fitness = hnp.arrays(np.float32, (P,), elements=st.integers(-2, 2).map(float))


def _key(seed):
    return jax.random.PRNGKey(seed)


def _pop(seed, fitness):
    k1, k2 = jax.random.split(_key(seed))
    return ga.Population(weights=jax.random.uniform(k1, (P, NW), jnp.float32, -30, 30),
                         legs=morphology.sample(k2, P), fitness=jnp.asarray(fitness, jnp.float32))


def _clean(f):
    f = np.asarray(f, np.float32)
    return np.where(np.isnan(f), -np.inf, f)


# --------------------------------------------------------------------------------------------------
# GA operators
# --------------------------------------------------------------------------------------------------

_tournament = jax.jit(variation.tournament, static_argnums=(2, 3))


@FAST
@given(seeds, fitness_arrays, st.sampled_from([1, 3, 5, P]))
def test_tournament_winners_in_range_deterministic_and_full_size_picks_a_best(seed, fitness, size):
    w = np.asarray(_tournament(_key(seed), fitness, P, size))
    assert w.shape == (P,) and w.dtype == np.int32 and ((0 <= w) & (w < P)).all()
    np.testing.assert_array_equal(w, _tournament(_key(seed), fitness, P, size))
    f = _clean(fitness)
    if size == P:  # everyone takes part: the winner has the best fitness (NaN counts as -inf)
        assert (f[w] == f.max()).all()
    if np.isnan(fitness[w]).any():  # a NaN only wins a tournament of NaN / -inf members
        assert np.sum(f == -np.inf) >= size


_crossover = jax.jit(variation.crossover)


@FAST
@given(seeds, seeds)
def test_crossover_children_are_complementary_gene_by_gene(seed_a, seed_b):
    a, b = _pop(seed_a, np.zeros(P)), _pop(seed_b, np.ones(P))
    c1, c2 = _crossover(_key(seed_a ^ seed_b), a, b)
    for x1, x2, xa, xb in ((c1.weights, c2.weights, a.weights, b.weights),
                           (c1.legs, c2.legs, a.legs, b.legs)):
        x1, x2, xa, xb = map(np.asarray, (x1, x2, xa, xb))
        assert x1.shape == xa.shape and x1.dtype == np.float32
        straight = (x1 == xa) & (x2 == xb)
        swapped = (x1 == xb) & (x2 == xa)
        assert (straight | swapped).all()
    assert np.isneginf(np.asarray(c1.fitness)).all() and np.isneginf(np.asarray(c2.fitness)).all()


MUTATION_CFGS = (ga.GAConfig(pop_size=P), ga.GAConfig(pop_size=P, replace_rate=0.5, modify_rate=0.5,
                                                     weight_offset=40.0, leg_offset_frac=1.0),
                 ga.GAConfig(pop_size=P, replace_rate=0.0, modify_rate=0.0))
_mutate = jax.jit(variation.mutate, static_argnums=(3,))


@FAST
@given(seeds, st.sampled_from(range(len(MUTATION_CFGS))), st.floats(0.0, 3.0))
def test_mutation_stays_in_bounds_keeps_shapes_and_is_deterministic(seed, which, spread):
    cfg = MUTATION_CFGS[which]
    k1, k2 = jax.random.split(_key(seed))
    # inputs anywhere, also far outside the bounds
    w = jax.random.normal(k1, (P, NW)) * 30.0 * (1.0 + spread)
    l = jnp.asarray(LOW) + (jnp.asarray(HIGH) - jnp.asarray(LOW)) * (
        jax.random.uniform(k2, (P, 8), minval=-spread, maxval=1.0 + spread))
    w2, l2 = _mutate(_key(seed + 1), w, l, cfg)
    w2, l2 = np.asarray(w2), np.asarray(l2)
    assert w2.shape == (P, NW) and l2.shape == (P, 8) and w2.dtype == l2.dtype == np.float32
    assert (np.abs(w2) <= policy.WEIGHT_BOUND).all()
    assert ((l2 >= LOW) & (l2 <= HIGH)).all()
    w3, l3 = _mutate(_key(seed + 1), w, l, cfg)
    np.testing.assert_array_equal(w2, w3)
    np.testing.assert_array_equal(l2, l3)
    if cfg.replace_rate == cfg.modify_rate == 0.0:  # no mutation: only the clipping
        np.testing.assert_array_equal(w2, np.clip(w, -policy.WEIGHT_BOUND, policy.WEIGHT_BOUND))
        np.testing.assert_array_equal(l2, np.clip(l, LOW, HIGH))


CROWD_CFGS = {"deterministic": ga.GAConfig(pop_size=P),
              "rtr": ga.GAConfig(pop_size=P, crowding="rtr", rtr_window=4)}


@functools.lru_cache(maxsize=None)
def _crowd(kind):
    cfg = CROWD_CFGS[kind]

    def run(key, pop, children, idx):
        a, b = ga._take(pop, idx[: P // 2]), ga._take(pop, idx[P // 2:])
        c1, c2 = ga._take(children, slice(0, None, 2)), ga._take(children, slice(1, None, 2))
        return ga.crowd(a, b, c1, c2, cfg, key, pop=pop, idx_a=idx[: P // 2], idx_b=idx[P // 2:])

    return jax.jit(run)


@FAST
@given(seeds, st.sampled_from(sorted(CROWD_CFGS)), st.one_of(fitness_arrays, tie_fitness),
       st.one_of(fitness_arrays, tie_fitness))
def test_crowding_keeps_size_never_lowers_a_slot_and_only_admits_children(seed, kind, f_pop,
                                                                           f_child):
    pop, children = _pop(seed, f_pop), _pop(seed + 1, f_child)
    idx = jax.random.randint(_key(seed + 2), (P,), 0, P)  # parents may repeat (tournaments)
    new = _crowd(kind)(_key(seed + 3), pop, children, idx)
    assert new.weights.shape == (P, NW) and new.legs.shape == (P, 8) and new.fitness.shape == (P,)
    old_f, new_f, child_f = _clean(pop.fitness), np.asarray(new.fitness), _clean(children.fitness)
    assert (new_f >= old_f).all()  # no slot ever gets worse; NaN is stored as -inf
    assert not np.isnan(new_f).any()
    nw, ow, cw = map(np.asarray, (new.weights, pop.weights, children.weights))
    for i in range(P):
        if (nw[i] == ow[i]).all():
            continue  # the occupant stayed
        src = [j for j in range(P) if (nw[i] == cw[j]).all()]
        assert src, "a slot holds someone who was neither its occupant nor a child"
        assert new_f[i] > old_f[i] and new_f[i] == child_f[src[0]]  # strictly fitter only
    np.testing.assert_array_equal(nw, _crowd(kind)(_key(seed + 3), pop, children, idx).weights)


_diversity = jax.jit(ga.diversity)


@FAST
@given(seeds)
def test_diversity_nonnegative_permutation_invariant_zero_for_clones(seed):
    legs = morphology.sample(_key(seed), P)
    d = float(_diversity(legs))
    assert d >= 0.0
    perm = np.random.default_rng(seed).permutation(P)
    np.testing.assert_allclose(float(_diversity(legs[perm])), d, rtol=1e-5)
    assert float(_diversity(jnp.tile(legs[:1], (P, 1)))) == 0.0


def _cheap_eval(key, weights, legs, env_params):
    err = jnp.mean(((legs - jnp.asarray(morphology.DEFAULT_LEGS)) / 50.0) ** 2, -1)
    return jnp.tanh(weights[:, :16].mean(-1)) * 100.0 - err + jax.random.normal(key, (P,))


_generation = ga.make_generation(ga.GAConfig(pop_size=P), _cheap_eval)


@FAST
@given(seeds)
def test_generation_keeps_size_and_bounds_counts_2p_and_is_deterministic(seed):
    pop = ga.init(_key(seed), ga.GAConfig(pop_size=P))
    new, stats = _generation(_key(seed + 1), pop, terrain.flat())
    assert new.weights.shape == (P, NW) and new.legs.shape == (P, 8)
    assert (np.abs(np.asarray(new.weights)) <= policy.WEIGHT_BOUND).all()
    legs = np.asarray(new.legs)
    assert ((legs >= LOW) & (legs <= HIGH)).all()
    assert int(stats.evaluations) == 2 * P and int(stats.nonfinite) == 0
    assert np.isfinite(np.asarray(new.fitness)).all()
    assert float(stats.best_fitness) == float(np.max(np.asarray(new.fitness)))
    again, _ = _generation(_key(seed + 1), pop, terrain.flat())
    chex.assert_trees_all_equal(new, again)


# --------------------------------------------------------------------------------------------------
# Environment mutation
# --------------------------------------------------------------------------------------------------


@st.composite
def env_params(draw):
    """Any valid environment: each feature present or not, values anywhere within the bounds."""
    def rng(bounds):
        (lo0, lo1), (hi0, hi1) = bounds
        lo = draw(st.floats(lo0, lo1))
        hi = draw(st.floats(max(hi0, lo), hi1))
        return (lo, hi)

    kw = {}
    if draw(st.booleans()):
        kw["roughness"] = draw(st.floats(*terrain.ROUGHNESS_BOUNDS))
    if draw(st.booleans()):
        kw["pit_gap"] = rng(terrain.PIT_BOUNDS)
    if draw(st.booleans()):
        kw["stump_height"] = rng(terrain.STUMP_BOUNDS)
    if draw(st.booleans()):
        kw["stair_height"] = rng(terrain.STAIR_BOUNDS)
        kw["stair_steps"] = draw(st.integers(*terrain.STAIR_STEPS_BOUNDS))
    return terrain.make(**kw)


_env_mutate = jax.jit(env_mutation.mutate)
_harden = jax.jit(env_mutation.harden)
_features = jax.jit(terrain.feature_vector)
STEP = np.array([env_mutation.ROUGHNESS_STEP, env_mutation.PIT_STEP, env_mutation.PIT_STEP,
                 env_mutation.STUMP_STEP, env_mutation.STUMP_STEP, env_mutation.STAIR_STEP,
                 env_mutation.STAIR_STEP, env_mutation.STEPS_STEP], np.float32)


@FAST
@given(seeds, env_params())
def test_env_mutation_valid_changed_bounded_step_and_deterministic(seed, parent):
    child = _env_mutate(_key(seed), parent)
    terrain.validate(child)  # within the docs/spec.md §3 mutation bounds
    fp, fc = np.asarray(_features(parent)), np.asarray(_features(child))
    assert (fp != fc).any()  # a mutation always changes something
    np.testing.assert_array_equal(fc, _features(_env_mutate(_key(seed), parent)))
    p, c = jax.tree.map(np.asarray, parent), jax.tree.map(np.asarray, child)
    for has in ("has_roughness", "has_pit", "has_stump", "has_stair"):
        assert getattr(c, has) >= getattr(p, has)  # features appear, never disappear
    present = np.array([p.has_roughness, p.has_pit, p.has_pit, p.has_stump, p.has_stump,
                        p.has_stair, p.has_stair, p.has_stair])
    # a feature that was present moves by at most one mutation step per entry
    assert (np.abs(fc - fp)[present] <= STEP[present] + 1e-5).all()
    first = {"has_pit": (slice(1, 3), terrain.PIT_FIRST),
             "has_stump": (slice(3, 5), terrain.STUMP_FIRST),
             "has_stair": (slice(5, 7), terrain.STAIR_FIRST)}
    for has, (sl, value) in first.items():
        if getattr(c, has) and not getattr(p, has):  # a new feature appears at its first value
            np.testing.assert_allclose(fc[sl], value, rtol=1e-6)


@FAST
@given(seeds, env_params(), st.integers(0, 4))
def test_harden_is_monotone_valid_and_touches_one_feature(seed, parent, feature):
    child = _harden(_key(seed), parent, feature)
    terrain.validate(child)
    fp, fc = np.asarray(_features(parent)), np.asarray(_features(child))
    assert (fc >= fp - 1e-6).all()  # hardening never makes anything easier
    owned = {0: [0], 1: [1, 2], 2: [3, 4], 3: [5, 6, 7], 4: [5, 6, 7]}[feature]
    others = np.setdiff1d(np.arange(8), owned)
    np.testing.assert_array_equal(fc[others], fp[others])


# --------------------------------------------------------------------------------------------------
# Novelty
# --------------------------------------------------------------------------------------------------

C = 12
archives = hnp.arrays(np.float32, (C, 8), elements=st.floats(0.0, 10.0, width=32))
masks = hnp.arrays(np.bool_, (C,))
vectors = hnp.arrays(np.float32, (8,), elements=st.floats(0.0, 10.0, width=32))
_novelty = jax.jit(novelty.novelty, static_argnums=(3,))
_in_archive = jax.jit(novelty.in_archive)


@FAST
@given(vectors, archives, masks, st.sampled_from([1, 3, 5]), seeds)
def test_novelty_nonnegative_ignores_masked_rows_and_row_order(vec, archive, mask, k, seed):
    n = float(_novelty(vec, archive, mask, k))
    assert n >= 0.0 and np.isfinite(n)
    if not mask.any():
        assert n == 0.0
    # unused rows do not matter
    garbage = np.where(mask[:, None], archive, 1e6).astype(np.float32)
    assert float(_novelty(vec, garbage, mask, k)) == n
    # nor does the order of the rows
    perm = np.random.default_rng(seed).permutation(C)
    np.testing.assert_allclose(float(_novelty(vec, archive[perm], mask[perm], k)), n, rtol=1e-5,
                               atol=1e-6)
    # the exact definition: mean distance to the (up to) k nearest present rows
    d = np.sort(np.linalg.norm(archive[mask].astype(np.float64) - vec, axis=1))[:k]
    np.testing.assert_allclose(n, d.mean() if len(d) else 0.0, rtol=1e-4, atol=1e-4)


@FAST
@given(archives, masks, st.integers(0, C - 1))
def test_an_archived_environment_is_recognised_and_has_zero_novelty_for_k1(archive, mask, row):
    mask = mask.copy()
    mask[row] = True
    vec = archive[row]
    assert bool(_in_archive(vec, archive, mask))
    assert float(_novelty(vec, archive, mask, 1)) == 0.0
    near = vec + np.float32(novelty.SAME_ATOL / 4)  # float32 round-off: still the same
    assert bool(_in_archive(near, archive, mask))
    only = np.zeros(C, bool)
    only[row] = True
    assert not bool(_in_archive(vec + np.float32(0.01), archive, only))  # a real difference
    assert not bool(_in_archive(vec, archive, np.zeros(C, bool)))  # masked rows do not count
