"""Static and RRI curricula: schedule, hardening exactly at the threshold, accounting."""

import jax
import jax.numpy as jnp
import numpy as np

from poetjax.stand_in import fake_eval_fn
from poetjax import curricula, ga, terrain

GCFG = ga.GAConfig(pop_size=8)
JUST_BELOW = float(np.nextafter(np.float32(150.0), np.float32(-np.inf)))


def threshold_eval(key, weights, legs, env):
    """Every individual scores exactly 150 (the RRI threshold), except just below it in stumps."""
    f = jnp.where(env.has_stump, JUST_BELOW, 150.0)
    return jnp.full((weights.shape[0],), f, jnp.float32)


def test_static_steps_and_accounting():
    cfg = curricula.StaticConfig(budget=1000, ga=GCFG)
    st = curricula.Static.init(jax.random.PRNGKey(0), cfg)
    for g in range(2):
        st, m = curricula.Static.step(st, cfg, fake_eval_fn)
        assert int(m["generation"]) == g + 1
    assert int(curricula.Static.evaluations(st)) == 2 * 2 * GCFG.pop_size
    np.testing.assert_array_equal(terrain.feature_vector(st.env), np.zeros(8))
    rec = curricula.Static.to_json(st, jax.device_get(m))
    assert rec["generation"] == 2 and rec["active_pairs"] == 1


def test_rri_initial_environments():
    envs = curricula.rri_environments(curricula.RRIConfig(ga=GCFG))
    f = np.asarray(terrain.feature_vector(envs))
    np.testing.assert_allclose(f, [[0, 0, 0, 0, 0, 0, 0, 0],
                                   [0, 0.1, 0.8, 0, 0, 0, 0, 0],
                                   [0.6, 0, 0, 0, 0, 0, 0, 0],
                                   [0, 0, 0, 0.1, 0.4, 0, 0, 0],
                                   [0, 0, 0, 0, 0, 0.1, 0.4, 2]], atol=1e-6)
    for i in range(5):
        terrain.validate(jax.tree.map(lambda x: x[i], envs))


def test_rri_schedule_and_hardening_exactly_at_threshold():
    cfg = curricula.RRIConfig(block=2, budget=10_000, ga=GCFG)
    st = curricula.RRI.init(jax.random.PRNGKey(0), cfg)
    idx, hardened = [], []
    for _ in range(10):
        st, m = curricula.RRI.step(st, cfg, threshold_eval)
        idx.append(int(m["env_index"]))
        hardened.append(bool(m["hardened"]))
    assert idx == [0, 0, 1, 1, 2, 2, 3, 3, 4, 4]
    # 150 hardens (pits, roughness, stairs: twice each); flat never; stumps (just below) never
    assert hardened == [False, False, True, True, True, True, False, False, True, True]
    assert st.hardenings.tolist() == [0, 2, 2, 0, 2]
    assert int(curricula.RRI.evaluations(st)) == 10 * 2 * GCFG.pop_size
    e = jax.tree.map(np.asarray, st.envs)
    np.testing.assert_allclose(e.pit_gap[1], [0.9, 1.6], atol=1e-5)  # two +0.4 steps
    assert 0.6 <= e.roughness[2] <= 1.8 + 1e-5  # two U(0, 0.6) steps
    np.testing.assert_allclose(e.stump_height[3], terrain.STUMP_FIRST)
    # stairs: each hardening is +0.2 on both height bounds or +1 step
    n_height = round((e.stair_height[4][0] - 0.1) / 0.2)
    n_steps = int(e.stair_steps[4]) - 2
    assert n_height + n_steps == 2 and n_height >= 0 and n_steps >= 0
    np.testing.assert_allclose(e.stair_height[4], np.array(terrain.STAIR_FIRST) + 0.2 * n_height,
                               atol=1e-5)
    np.testing.assert_array_equal(terrain.feature_vector(st.envs)[0], np.zeros(8))
    rec = curricula.RRI.to_json(st, jax.device_get(m))
    assert rec["env_name"] == "stairs" and rec["hardenings"] == [0, 2, 2, 0, 2]

