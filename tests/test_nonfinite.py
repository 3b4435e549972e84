"""Non-finite physics is contained: an episode whose state would become NaN/inf ends with the fall
penalty (-100), is flagged and counted (``EpisodeStats.nonfinite`` -> ``GenStats.nonfinite`` ->
POET / Static / RRI metrics -> metrics.jsonl ``nonfinite``), and every other episode's fitness stays
finite and unchanged. The physics functions are the ones tests/test_env.py compiles (same HLO, so
the persistent compilation cache serves them)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from poetjax import env, evaluate, ga, morphology, poet, policy, terrain

P, R, HORIZON = 2, 2, 25
EXTREME_LEGS = jnp.stack([jnp.asarray(morphology.LOW),  # the smallest body
                          jnp.asarray(morphology.HIGH)])  # the largest
HARDEST = terrain.make(roughness=terrain.ROUGHNESS_BOUNDS[1], pit_gap=(10.0, 10.0),
                       stump_height=(5.0, 5.0), stair_height=(5.0, 5.0),
                       stair_steps=terrain.STAIR_STEPS_BOUNDS[1])
episodes = jax.jit(evaluate.episodes, static_argnums=(4, 5))  # as tests/test_env.py jits it
KEY = jax.random.PRNGKey(11)


def _weights():
    """+-30 (the GA's weight bound) everywhere: the most violent controllers there are."""
    w = policy.init(jax.random.PRNGKey(1), P)
    return jnp.where(w >= 0, policy.WEIGHT_BOUND, -policy.WEIGHT_BOUND).astype(jnp.float32)


def _finite(tree):
    return all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(tree)
               if jnp.issubdtype(x.dtype, jnp.floating))


def test_extreme_weights_and_bodies_on_hardest_terrain_are_contained():
    st = episodes(KEY, _weights(), EXTREME_LEGS, HARDEST, R, HORIZON)
    assert _finite(st)  # returns, positions, penetrations: all finite
    nf = np.asarray(st.nonfinite)
    # whatever blew up (if anything did) ended as a fall, with the fall penalty in its return
    assert np.asarray(st.fell)[nf].all()
    assert (np.asarray(st.length)[nf] < HORIZON).all()

    # force it: a NaN weight makes body 0's actions NaN, so its physics goes non-finite at once
    w = _weights().at[0, 5].set(jnp.nan)
    bad = episodes(KEY, w, EXTREME_LEGS, HARDEST, R, HORIZON)
    assert np.asarray(bad.nonfinite[0]).all() and np.asarray(bad.fell[0]).all()
    np.testing.assert_array_equal(bad.ret[0], env.FALL_REWARD)  # its one step: the fall penalty
    np.testing.assert_array_equal(bad.length[0], 1)
    assert _finite(bad)
    # the other individual's episodes are exactly what they are without the NaN neighbour
    for x, y in zip(jax.tree.leaves(st), jax.tree.leaves(bad)):
        np.testing.assert_array_equal(np.asarray(x)[1], np.asarray(y)[1])


def test_make_eval_fn_with_nonfinite_counts_per_individual(monkeypatch):
    fn = evaluate.make_eval_fn(3, 10).with_nonfinite
    ret = jnp.array([[1.0, 2.0, 3.0], [-100.0, 5.0, -100.0]])
    nonf = jnp.array([[False, False, False], [True, False, True]])

    def fake_episodes(key, weights, legs, env_params, rollouts, max_steps, devices=1, slots=None):
        assert (rollouts, max_steps, devices, slots) == (3, 10, 1, None)
        z = jnp.zeros_like(ret)
        return evaluate.EpisodeStats(ret=ret, length=z, fell=nonf, finished=nonf & False,
                                     nonfinite=nonf, max_pen=z, max_vpen=z, max_limit=z, final_x=z)

    monkeypatch.setattr(evaluate, "episodes", fake_episodes)
    fitness, count = fn(None, None, None, None)
    np.testing.assert_allclose(fitness, [2.0, -65.0])
    np.testing.assert_array_equal(count, [0, 2])


CFG = ga.GAConfig(pop_size=8)


def _blowing_up_eval(key, weights, legs, env_params):
    """Individual 0 of every call has a NaN fitness (a plain eval_fn whose simulation blew up);
    the others are finite."""
    f = jnp.tanh(weights[:, :8].mean(-1)) * 100.0
    return jnp.where(jnp.arange(weights.shape[0]) == 0, jnp.nan, f)


def _with_nonfinite(key, weights, legs, env_params):
    """And every individual reports one non-finite (already penalised) episode."""
    return _blowing_up_eval(key, weights, legs, env_params), jnp.ones(weights.shape[0], jnp.int32)


_blowing_up_eval.with_nonfinite = _with_nonfinite


def test_ga_generation_counts_nonfinite_and_keeps_fitness_finite():
    pop = ga.init(jax.random.PRNGKey(0), CFG)
    new, stats = ga.make_generation(CFG, _blowing_up_eval)(jax.random.PRNGKey(1), pop, terrain.flat())
    # 2P reported episodes + one NaN fitness per eval_fn call (re-evaluation and children)
    assert int(stats.nonfinite) == 2 * CFG.pop_size + 2
    assert np.isfinite(float(stats.best_fitness)) and np.isfinite(float(stats.median_fitness))
    f = np.asarray(new.fitness)
    assert not np.isnan(f).any() and np.isfinite(f).sum() >= CFG.pop_size - 2  # NaN -> -inf
    assert int(ga.nonfinite_of(stats.replace(nonfinite=None))) == 0  # optimisers that do not count


def test_poet_metrics_count_nonfinite_of_active_pairs_only():
    cfg = poet.POETConfig(max_pairs=2, num_children=2, archive_capacity=8, ga=CFG)
    state = poet.init(jax.random.PRNGKey(0), cfg)
    stats = jax.vmap(lambda p, n: ga.stats(p, 2 * CFG.pop_size, n))(state.pop, jnp.array([3, 5]))
    m = poet._summary(state, stats, poet._empty_transfer_info(cfg), poet._empty_create_info(cfg),
                      False, False, cfg)
    assert int(m["nonfinite"]) == 3  # slot 1 is padding (inactive): not counted
