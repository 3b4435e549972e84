"""Tests of poetjax.ga: operators (statistically), crowding semantics, determinism, generation, vmap."""

from __future__ import annotations

import dataclasses
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from poetjax import ga, morphology, policy, variation
from poetjax.morphology import HIGH, LOW

SMALL = ga.GAConfig(pop_size=32)
RANGE = (HIGH - LOW).astype(np.float32)

# Jitted operators (eager dispatch of many small ops is slower than one compile on 2 cores).
tournament = jax.jit(variation.tournament, static_argnums=(2, 3))
crossover = jax.jit(variation.crossover)
mutate = jax.jit(variation.mutate, static_argnums=3)
crowd = jax.jit(ga.crowd, static_argnums=4)


def fake_eval(key, weights, legs, target):
    """Cheap noisy objective: legs near ``target`` (8,), plus a tiny weight term."""
    noise = 0.01 * jax.random.normal(key, (weights.shape[0],), jnp.float32)
    return (-jnp.sum(((legs - target) / RANGE) ** 2, axis=-1) + 1e-3 * jnp.mean(weights, axis=-1)
            + noise)


TARGET = jnp.asarray(LOW + 0.8 * RANGE)


def within(count, n, p, sigmas=5.0):
    """Binomial count within ``sigmas`` standard deviations of n * p."""
    return abs(count - n * p) <= sigmas * math.sqrt(n * p * (1 - p)) + 1


def make_pop(key, n, fitness=None):
    k1, k2, k3 = jax.random.split(key, 3)
    f = jax.random.normal(k3, (n,)) if fitness is None else jnp.asarray(fitness, jnp.float32)
    return ga.Population(weights=policy.init(k1, n), legs=morphology.sample(k2, n), fitness=f)


# ------------------------------------------------------------------------------------------- config


def test_config_defaults_and_hashable():
    cfg = ga.GAConfig()
    assert (cfg.pop_size, cfg.rollouts, cfg.tournament_size) == (192, 4, 5)
    assert (cfg.replace_rate, cfg.modify_rate, cfg.weight_offset) == (0.0075, 0.075, 0.2)
    assert cfg.init_bound == 1.0 and cfg.leg_offset_frac == 0.16 and cfg.crowding == "deterministic" and cfg.rtr_window == 20
    assert hash(cfg) == hash(ga.GAConfig()) and cfg.num_pairs == 96
    np.testing.assert_allclose(cfg.leg_offset, 0.16 * RANGE, rtol=1e-6)
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.pop_size = 10
    ga.GAConfig(pop_size=8)  # rtr_window only matters for crowding="rtr"


@pytest.mark.parametrize("field, value", [
    ("pop_size", 7), ("pop_size", 0), ("pop_size", 4.0), ("pop_size", True), ("rollouts", 0),
    ("tournament_size", 0), ("tournament_size", 193), ("replace_rate", -0.1), ("replace_rate", 1.5),
    ("modify_rate", float("nan")), ("weight_offset", -1.0), ("leg_offset_frac", 2.0),
    ("crowding", "random"), ("rtr_window", 0), ("init_bound", 0.0), ("init_bound", 31.0),
])
def test_config_validation_names_field(field, value):
    with pytest.raises(ValueError, match=rf"GAConfig\.{field} = "):
        ga.GAConfig(**{field: value})


def test_config_rtr_window_checked_against_pop_size_for_rtr():
    with pytest.raises(ValueError, match=r"GAConfig\.rtr_window = 40.*pop_size=32"):
        ga.GAConfig(pop_size=32, crowding="rtr", rtr_window=40)
    ga.GAConfig(pop_size=32, crowding="rtr", rtr_window=32)


# ------------------------------------------------------------------------------------------ init


def test_init():
    pop = ga.init(jax.random.key(0), SMALL)
    assert pop.weights.shape == (32, policy.NUM_WEIGHTS) and pop.weights.dtype == jnp.float32
    assert pop.legs.shape == (32, 8) and pop.fitness.shape == (32,)
    assert np.all(np.isneginf(pop.fitness))
    assert np.abs(pop.weights).max() <= 1.0
    assert np.all(pop.legs >= LOW) and np.all(pop.legs <= HIGH)


@pytest.mark.optimized  # bit-identity of two programs: holds for optimised code
def test_init_bound_scales_the_initial_and_redrawn_weights_only():
    """``init_bound`` b: initial weights U(-b, b) and replacement redraws U(-b, b); legs and the
    modification offsets are unchanged."""
    cfg = ga.GAConfig(pop_size=32, init_bound=0.3)
    key = jax.random.key(0)
    w = np.asarray(ga.init(key, cfg).weights)
    assert np.abs(w).max() <= 0.3 and abs(w.var() - 0.09 / 3) < 0.002
    np.testing.assert_array_equal(ga.init(key, cfg).legs, ga.init(key, SMALL).legs)
    np.testing.assert_allclose(w, 0.3 * np.asarray(ga.init(key, SMALL).weights), rtol=1e-6)
    cfg = ga.GAConfig(modify_rate=0.0, init_bound=0.3)
    w, _ = mutate(jax.random.key(9), jnp.full((192, policy.NUM_WEIGHTS), 5.0), jnp.asarray(HIGH), cfg)
    r = np.asarray(w)[np.asarray(w) != 5.0]
    assert within(r.size, w.size, cfg.replace_rate)
    assert np.abs(r).max() <= 0.3 and abs(r.var() - 0.09 / 3) < 0.005


# ------------------------------------------------------------------------------------- tournament


def test_tournament_best_wins_with_prob_size_over_pop():
    n = 192 * 200
    fitness = jax.random.normal(jax.random.key(1), (192,))
    winners = np.asarray(tournament(jax.random.key(2), fitness, n, 5))
    assert winners.shape == (n,)
    ranks = np.argsort(np.argsort(-np.asarray(fitness)))[winners]  # 0 = best
    assert within((ranks == 0).sum(), n, 5 / 192)
    assert ranks.max() <= 192 - 5  # distinct members: the 4 worst can never win
    # The whole winner-rank distribution is the without-replacement one: C(P-1-r, s-1) / C(P, s).
    expected = np.array([math.comb(191 - r, 4) / math.comb(192, 5) for r in range(5)])
    for r in range(5):
        assert within((ranks == r).sum(), n, expected[r])


def test_tournament_distinct_members():
    # With size == pop the members are the whole population: the best always wins.
    fitness = jnp.array([0.3, -1.0, 2.0, 1.9, 0.0])
    assert np.all(tournament(jax.random.key(3), fitness, 1000, 5) == 2)
    members = np.asarray(variation.sample_distinct(jax.random.key(4), 10, 2000, 4))
    assert all(len(set(row)) == 4 for row in members)
    assert members.min() >= 0 and members.max() <= 9
    # every index equally likely to be a member: 2000 * 4 / 10 = 800 each
    assert all(within(c, 2000 * 4, 0.1) for c in np.bincount(members.ravel(), minlength=10))


def test_tournament_nan_never_wins():
    fitness = jnp.array([jnp.nan, 0.0, 1.0, jnp.nan])
    winners = tournament(jax.random.key(5), fitness, 500, 3)
    assert not np.isin(np.asarray(winners), [0, 3]).any()


# -------------------------------------------------------------------------------------- crossover


def test_crossover_preserves_genes_and_mixes():
    a, b = make_pop(jax.random.key(6), 96), make_pop(jax.random.key(7), 96)
    c1, c2 = crossover(jax.random.key(8), a, b)
    for name in ("weights", "legs"):
        xa, xb, y1, y2 = (np.asarray(getattr(p, name)) for p in (a, b, c1, c2))
        assert np.array_equal(y1 + y2, xa + xb)
        assert np.all(((y1 == xa) & (y2 == xb)) | ((y1 == xb) & (y2 == xa)))
        assert np.all(xa != xb)
        assert within((y1 == xa).sum(), xa.size, 0.5)
    assert np.all(np.isneginf(c1.fitness)) and np.all(np.isneginf(c2.fitness))


# --------------------------------------------------------------------------------------- mutation


def test_mutation_replacement_rate_and_values():
    cfg = ga.GAConfig(modify_rate=0.0)
    w0 = jnp.full((192, policy.NUM_WEIGHTS), 5.0)  # outside U(-1, 1): replaced genes are visible
    l0 = jnp.broadcast_to(jnp.asarray(HIGH), (20000, 8))
    w, l = mutate(jax.random.key(9), w0, l0, cfg)
    w, l = np.asarray(w), np.asarray(l)
    changed = w != 5.0
    assert within(changed.sum(), w.size, cfg.replace_rate)
    assert np.abs(w[changed]).max() <= 1.0
    r = w[changed]
    assert abs(r.mean()) < 0.1 and abs(r.var() - 1 / 3) < 0.05  # U(-1, 1)
    changed_l = l != HIGH
    assert within(changed_l.sum(), l.size, cfg.replace_rate)
    u = ((l - LOW) / RANGE)[changed_l]  # uniform in bounds
    assert u.min() >= 0 and u.max() <= 1 and abs(u.mean() - 0.5) < 0.1


def test_mutation_modification_rate_and_offsets():
    cfg = ga.GAConfig(replace_rate=0.0)
    w0 = jnp.zeros((192, policy.NUM_WEIGHTS))
    mid = (LOW + HIGH) / 2
    l0 = jnp.broadcast_to(jnp.asarray(mid), (20000, 8))
    w, l = mutate(jax.random.key(10), w0, l0, cfg)
    w, l = np.asarray(w), np.asarray(l)
    d = w[w != 0]
    assert within(d.size, w.size, cfg.modify_rate)
    assert np.abs(d).max() <= 0.2 and np.abs(d).max() > 0.199
    assert abs(d.mean()) < 0.005 and abs(d.var() - 0.2 ** 2 / 3) < 0.001  # U(-0.2, 0.2)
    dl = (l - mid) / RANGE  # offsets as a fraction of each gene's range
    mask = l != mid
    assert within(mask.sum(), l.size, cfg.modify_rate)
    assert np.abs(dl[mask]).max() <= 0.16 + 1e-5 and np.abs(dl[mask]).max() > 0.158
    for j in range(8):  # every gene uses its own range
        dj = dl[mask[:, j], j]
        assert abs(dj.var() - 0.16 ** 2 / 3) < 0.002


def test_mutation_stays_in_bounds_from_extreme_values():
    cfg = ga.GAConfig(replace_rate=0.05, modify_rate=1.0, weight_offset=5.0, leg_offset_frac=1.0)
    key = jax.random.key(11)
    w = jnp.where(jnp.arange(policy.NUM_WEIGHTS) % 2 == 0, 30.0, -30.0) * jnp.ones((16, 1))
    l = jnp.concatenate([jnp.broadcast_to(jnp.asarray(LOW), (8, 8)),
                         jnp.broadcast_to(jnp.asarray(HIGH), (8, 8))])
    for _ in range(30):
        key, sub = jax.random.split(key)
        w, l = mutate(sub, w, l, cfg)
        assert np.abs(np.asarray(w)).max() <= 30.0
        assert np.all(np.asarray(l) >= LOW) and np.all(np.asarray(l) <= HIGH)
    assert np.abs(np.asarray(w)).max() == 30.0  # clipping actually happened


# --------------------------------------------------------------------------------------- crowding


def _pair(legs_a, legs_b, legs_c1, legs_c2, fa, fb, f1, f2):
    mk = lambda legs, f, tag: ga.Population(  # noqa: E731
        weights=jnp.full((1, policy.NUM_WEIGHTS), tag, jnp.float32),
        legs=jnp.asarray(legs, jnp.float32)[None], fitness=jnp.array([f], jnp.float32))
    return (mk(legs_a, fa, 1.0), mk(legs_b, fb, 2.0), mk(legs_c1, f1, 3.0), mk(legs_c2, f2, 4.0))


def test_dc_pairs_with_more_similar_parent_and_strict_replacement():
    cfg = ga.GAConfig(pop_size=2, tournament_size=2)
    A, B = LOW, HIGH
    near_a, near_b = LOW + 0.1 * RANGE, HIGH - 0.1 * RANGE
    # c1 resembles b, c2 resembles a: swapped pairing. Both children fitter -> both replace.
    out = crowd(*_pair(A, B, near_b, near_a, 0.0, 0.0, 1.0, 2.0), cfg)
    assert out.fitness.tolist() == [2.0, 1.0]
    assert out.weights[:, 0].tolist() == [4.0, 3.0]
    # Tie: parent stays. Worse: parent stays.
    out = crowd(*_pair(A, B, near_a, near_b, 1.0, 1.0, 1.0, 0.5), cfg)
    assert out.fitness.tolist() == [1.0, 1.0] and out.weights[:, 0].tolist() == [1.0, 2.0]
    # Straight pairing, only c2 fitter than its parent b.
    out = crowd(*_pair(A, B, near_a, near_b, 5.0, 0.0, 4.0, 0.5), cfg)
    assert out.fitness.tolist() == [5.0, 0.5] and out.weights[:, 0].tolist() == [1.0, 4.0]
    # The "<=" tie of the pairing rule (children equidistant) is the straight pairing.
    out = crowd(*_pair(A, A, B, B, 0.0, 1.0, 0.5, 0.5), cfg)
    assert out.fitness.tolist() == [0.5, 1.0] and out.weights[:, 0].tolist() == [3.0, 2.0]


def _random_crowd_inputs(key, n):
    ks = jax.random.split(key, 4)
    return tuple(make_pop(k, n) for k in ks)


@pytest.mark.parametrize("crowding", ["deterministic", "rtr"])
def test_crowding_properties(crowding):
    n = 48
    cfg = ga.GAConfig(pop_size=2 * n, crowding=crowding, rtr_window=10)
    a, b, c1, c2 = _random_crowd_inputs(jax.random.key(12), n)
    out = crowd(a, b, c1, c2, cfg, jax.random.key(13))
    old = ga._concat(a, b)
    assert out.fitness.shape == (2 * n,) and out.weights.shape == (2 * n, policy.NUM_WEIGHTS)
    everyone = np.concatenate([old.fitness, c1.fitness, c2.fitness])
    assert out.fitness.max() == everyone.max()  # the best of all compared survives
    assert np.all(out.fitness >= old.fitness)  # no slot gets worse
    kept = np.asarray(out.fitness == old.fitness)
    assert np.array_equal(out.weights[kept], old.weights[kept])
    # a replaced slot holds a child with its genes and fitness, strictly fitter than the parent
    children = ga._concat(c1, c2)
    for i in np.flatnonzero(~kept):
        j = np.flatnonzero(np.asarray(children.fitness) == float(out.fitness[i]))
        assert len(j) == 1
        assert np.array_equal(out.legs[i], children.legs[j[0]])
        assert np.array_equal(out.weights[i], children.weights[j[0]])
    assert 0 < (~kept).sum() < 2 * n


def test_rtr_replaces_most_similar_only_if_strictly_fitter():
    cfg = ga.GAConfig(pop_size=8, crowding="rtr", rtr_window=8)  # window = whole population
    pop = make_pop(jax.random.key(14), 8, fitness=jnp.arange(8.0))
    child = ga.Population(weights=jnp.full((1, policy.NUM_WEIGHTS), 9.0), legs=pop.legs[5:6] + 0.01,
                          fitness=jnp.array([5.5]))
    worse = child.replace(fitness=jnp.array([-1.0]))
    tie = child.replace(legs=pop.legs[6:7], fitness=jnp.array([6.0]))
    for c2 in (worse, tie):
        out = crowd(child, child, child, c2, cfg, jax.random.key(15), pop=pop)
        f = np.asarray(pop.fitness).copy()
        f[5] = 5.5
        assert out.fitness.tolist() == f.tolist()
        assert np.all(out.weights[5] == 9.0)
        assert np.array_equal(np.delete(np.asarray(out.weights), 5, 0),
                              np.delete(np.asarray(pop.weights), 5, 0))
    with pytest.raises(ValueError, match="key"):
        crowd(child, child, child, child, cfg, None, pop=pop)


def test_dc_duplicate_parents_into_population_slots():
    # Population of 4; three pairs all use slot 0 (twice in pair 0). Slot 0 keeps the fittest of
    # its occupant and challengers, earliest challenger on a tie; other slots untouched.
    cfg = ga.GAConfig(pop_size=4, tournament_size=2)
    pop = make_pop(jax.random.key(16), 4, fitness=[1.0, 1.0, 1.0, 1.0])
    idx_a = jnp.array([0, 0, 0])
    idx_b = jnp.array([0, 2, 3])
    pa, pb = ga._take(pop, idx_a), ga._take(pop, idx_b)
    # children are clones of their parents (so the pairing is straight) with chosen fitness
    f1, f2 = jnp.array([3.0, 2.0, 0.5]), jnp.array([1.5, 0.0, 4.0])
    c1 = pa.replace(weights=pa.weights + 100.0 + jnp.arange(3.0)[:, None], fitness=f1)
    c2 = pb.replace(weights=pb.weights + 200.0 + jnp.arange(3.0)[:, None], fitness=f2)
    out = crowd(pa, pb, c1, c2, cfg, pop=pop, idx_a=idx_a, idx_b=idx_b)
    assert out.fitness.tolist() == [3.0, 1.0, 1.0, 4.0]
    np.testing.assert_array_equal(out.weights[0], pop.weights[0] + 100.0)
    np.testing.assert_array_equal(out.weights[1:3], pop.weights[1:3])
    np.testing.assert_array_equal(out.weights[3], pop.weights[3] + 202.0)
    # tie between two challengers: the earlier (pair 0's child 1) wins
    out = crowd(pa, pb, c1.replace(fitness=jnp.array([3.0, 3.0, 0.0])), c2, cfg,
                   pop=pop, idx_a=idx_a, idx_b=idx_b)
    np.testing.assert_array_equal(out.weights[0], pop.weights[0] + 100.0)


def test_diversity():
    legs = jnp.array([LOW, HIGH, LOW])
    d = float(RANGE.sum())
    # individual means: (d + 0)/2, (d + d)/2, (0 + d)/2 -> mean 2d/3
    np.testing.assert_allclose(ga.diversity(legs), 2 * d / 3, rtol=1e-6)
    assert float(ga.diversity(jnp.broadcast_to(jnp.asarray(LOW), (5, 8)))) == 0.0
    assert float(ga.diversity(jnp.asarray(LOW)[None])) == 0.0


# ------------------------------------------------------------------------------------- generation


@pytest.fixture(scope="module")
def gen_small():
    return ga.make_generation(SMALL, fake_eval)


@pytest.fixture(scope="module")
def run_small(gen_small):
    key = jax.random.key(17)
    k0, key = jax.random.split(key)
    pop = ga.init(k0, SMALL)
    start_best = float(fake_eval(jax.random.key(99), pop.weights, pop.legs, TARGET).max())
    history = []
    for _ in range(20):
        key, sub = jax.random.split(key)
        pop, st = gen_small(sub, pop, TARGET)
        history.append(st)
    return start_best, pop, history


def test_generation_improves_and_counts(run_small):
    start_best, pop, history = run_small
    best = [float(s.best_fitness) for s in history]
    assert best[-1] > start_best + 0.2 and best[-1] > -0.05, (start_best, best)
    assert float(history[-1].mean_fitness) > float(history[0].mean_fitness)
    assert all(int(s.evaluations) == 2 * SMALL.pop_size for s in history)
    assert history[-1].evaluations.dtype == jnp.int32
    s = history[-1]
    assert s.best_legs.shape == (8,) and s.best_weights.shape == (policy.NUM_WEIGHTS,)
    assert float(s.best_fitness) == float(pop.fitness.max())
    np.testing.assert_array_equal(s.best_legs, pop.legs[int(np.argmax(pop.fitness))])
    np.testing.assert_allclose(s.median_fitness, np.median(pop.fitness), rtol=1e-6)
    np.testing.assert_allclose(s.diversity, ga.diversity(pop.legs), rtol=1e-6)
    assert float(s.diversity) < float(history[0].diversity)  # converging on the target
    assert pop.fitness.shape == (32,) and np.all(np.isfinite(pop.fitness))
    assert np.abs(np.asarray(pop.weights)).max() <= 30
    assert np.all(np.asarray(pop.legs) >= LOW) and np.all(np.asarray(pop.legs) <= HIGH)


def test_generation_deterministic(gen_small):
    pop = ga.init(jax.random.key(18), SMALL)
    r1 = gen_small(jax.random.key(19), pop, TARGET)
    r2 = gen_small(jax.random.key(19), pop, TARGET)
    r3 = gen_small(jax.random.key(20), pop, TARGET)
    chex.assert_trees_all_equal(r1, r2)
    assert not np.array_equal(r1[0].weights, r3[0].weights)
    assert not np.array_equal(r1[0].fitness, r3[0].fitness)


def test_generation_matches_static_argnames_jit(gen_small):
    pop = ga.init(jax.random.key(21), SMALL)
    f = jax.jit(ga.generation, static_argnames=("cfg", "eval_fn"))
    r1 = f(jax.random.key(22), pop, TARGET, cfg=SMALL, eval_fn=fake_eval)
    r2 = gen_small(jax.random.key(22), pop, TARGET)
    chex.assert_trees_all_equal(r1, r2)


def test_generation_vmapped_over_pairs_equals_separate(gen_small):
    keys = jax.random.split(jax.random.key(23), 3)
    pops = jax.vmap(lambda k: ga.init(k, SMALL))(jax.random.split(jax.random.key(24), 3))
    targets = jnp.stack([TARGET, jnp.asarray(LOW + 0.2 * RANGE), jnp.asarray(HIGH)])
    vgen = jax.jit(jax.vmap(lambda k, p, e: ga.generation(k, p, e, SMALL, fake_eval)))
    vpop, vst = vgen(keys, pops, targets)
    for i in range(3):
        pop_i, st_i = gen_small(keys[i], jax.tree.map(lambda x: x[i], pops), targets[i])
        chex.assert_trees_all_close(jax.tree.map(lambda x: x[i], (vpop, vst)), (pop_i, st_i),
                                    rtol=1e-6, atol=1e-6)
        np.testing.assert_array_equal(vpop.weights[i], pop_i.weights)  # genes bit-identical


def _two_call_generation(key, pop, env_params, cfg, eval_fn):
    """The generation as two eval_fn calls (the population, then its children): what
    ``ga.generation``'s two-pass loop must compute."""
    k_eval, k_tour, k_shuf, k_cross, k_mut, k_child, k_crowd = jax.random.split(key, 7)
    best_in = jnp.argmax(pop.fitness)
    pop, ev_pop = ga._evaluate_counted(k_eval, pop, env_params, eval_fn)
    idx_a, idx_b = ga._parents(k_tour, k_shuf, pop, cfg)
    children = ga._breed((k_tour, k_shuf, k_cross, k_mut), pop, cfg)
    children, ev_child = ga._evaluate_counted(k_child, children, env_params, eval_fn)
    take = lambda p, i: jax.tree.map(lambda x: x[i], p)
    new = ga.crowd(take(pop, idx_a), take(pop, idx_b), take(children, slice(0, None, 2)),
                   take(children, slice(1, None, 2)), cfg, k_crowd, pop=pop, idx_a=idx_a,
                   idx_b=idx_b)
    return new, ga.stats(new, 2 * pop.fitness.shape[0], ev_pop.nonfinite + ev_child.nonfinite,
                         fresh_best=pop.fitness[best_in],
                         env_steps=ev_pop.env_steps + ev_child.env_steps)


def test_generation_loop_is_the_two_evaluations_and_traces_the_eval_once(gen_small):
    """Steps 1 and 4 run as one loop of two passes: the same result as two eval_fn calls, and
    the eval_fn traced once (the physics' episode loop is compiled once per generation)."""
    key, pop = jax.random.key(31), ga.init(jax.random.key(32), SMALL)
    pop = pop.replace(fitness=jax.random.normal(jax.random.key(33), (SMALL.pop_size,)))
    ref = jax.jit(_two_call_generation, static_argnums=(3, 4))(key, pop, TARGET, SMALL, fake_eval)
    new = gen_small(key, pop, TARGET)
    chex.assert_trees_all_close(new, ref, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(new[0].legs, ref[0].legs)  # the same survivors
    traced = []

    def counted(k, w, l, t):
        traced.append(w.shape)
        return fake_eval(k, w, l, t)

    ga.make_generation(SMALL, counted).lower(key, pop, TARGET)
    assert traced == [(SMALL.pop_size, policy.NUM_WEIGHTS)]


def test_generation_rtr_runs_and_improves():
    cfg = ga.GAConfig(pop_size=16, crowding="rtr", rtr_window=8)
    gen = ga.make_generation(cfg, fake_eval)
    key = jax.random.key(25)
    pop = ga.init(jax.random.key(26), cfg)
    first = None
    for _ in range(8):
        key, sub = jax.random.split(key)
        pop, st = gen(sub, pop, TARGET)
        first = float(st.best_fitness) if first is None else first
    assert float(st.best_fitness) > first and int(st.evaluations) == 32


def test_generation_rejects_wrong_pop_size():
    pop = ga.init(jax.random.key(27), ga.GAConfig(pop_size=8))
    with pytest.raises(ValueError, match="pop_size"):
        ga.generation(jax.random.key(0), pop, TARGET, SMALL, fake_eval)


def test_fresh_copies_make_the_fresh_best_a_mean_over_at_least_four_rollouts():
    assert [dataclasses.replace(SMALL, rollouts=r).fresh_copies for r in (1, 2, 3, 4, 5)] \
        == [3, 1, 1, 0, 0]


def test_one_rollout_generation_scores_its_best_on_three_more_copies():
    """At rollouts = 1 the best going in is re-evaluated with 3 copies beside the population in
    the same call: fresh_best is the mean of those 4 values, the copies are not counted as the
    GA's evaluations, and every slot of the next population holds its occupant's single
    evaluation from that call or a fitter child."""
    cfg = dataclasses.replace(SMALL, rollouts=1)
    p, key = cfg.pop_size, jax.random.key(41)
    pop = ga.init(jax.random.key(42), cfg)
    pop = pop.replace(fitness=jax.random.normal(jax.random.key(43), (p,)))
    best_in = int(jnp.argmax(pop.fitness))
    new, st = jax.jit(ga.generation, static_argnames=("cfg", "eval_fn"))(
        key, pop, TARGET, cfg=cfg, eval_fn=fake_eval)
    k_eval = jax.random.split(key, 7)[0]
    idx = np.r_[np.arange(p), [best_in] * 3]
    f = np.asarray(fake_eval(k_eval, pop.weights[idx], pop.legs[idx], TARGET))
    want = f[[best_in, p, p + 1, p + 2]].mean()
    np.testing.assert_allclose(float(st.fresh_best), want, rtol=1e-5, atol=1e-6)
    assert np.std(f[[best_in, p, p + 1, p + 2]]) > 1e-3  # four distinct draws, not one repeated
    assert int(st.evaluations) == 2 * p  # the copies measure; they are not the GA's evaluations
    # every slot holds its occupant's evaluation from that call, or a strictly fitter child
    nf = np.asarray(new.fitness)
    assert nf.shape == (p,) and np.all(nf >= f[:p] - 1e-5) and np.any(np.abs(nf - f[:p]) < 1e-5)
