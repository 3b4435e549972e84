"""The brax Env adapter: API shape, parity with poetjax.env, and a few steps of brax's own PPO."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from poetjax import env, morphology, terrain
from poetjax.brax_env import WalkerEnv, train_ppo


@pytest.mark.slow
def test_adapter_matches_poetjax_env():
    e = WalkerEnv(morphology.DEFAULT_LEGS, terrain.make(roughness=1.0), max_steps=50)
    assert e.observation_size == 24 and e.action_size == 4
    key = jax.random.PRNGKey(0)
    a = jnp.array([0.3, -0.5, 0.2, 0.1])

    legs, params = morphology.default_legs(), terrain.make(roughness=1.0)

    def both(key, a):  # the adapter and poetjax.env in one program: XLA compiles their common
        s = e.reset(key)  # physics once
        ws = env.reset(key, legs, params)
        return s, e.step(s, a), ws, env.step(ws, a, 50)

    s, s1, ws, ws1 = jax.jit(both)(key, a)
    np.testing.assert_allclose(s.obs, ws.obs, atol=1e-6)
    np.testing.assert_allclose(s1.obs, ws1.obs, atol=1e-6)
    np.testing.assert_allclose(s1.reward, ws1.reward, atol=1e-6)
    assert float(s1.metrics["x"]) == float(ws1.hull_pos[0]) and float(s1.reward) != 0.0
    assert s1.done.dtype == jnp.float32 and float(s1.done) == float(ws1.done)


def test_adapter_validates_inputs():
    with pytest.raises(ValueError, match="legs"):
        WalkerEnv(np.full(8, 100.0))
    with pytest.raises(ValueError, match="roughness"):
        WalkerEnv(None, terrain.make(roughness=20.0, check=False))


@pytest.mark.slow
def test_brax_ppo_trains_a_few_steps():
    e = WalkerEnv(max_steps=30)
    make_policy, params, metrics = train_ppo(
        e, num_timesteps=240, episode_length=30, num_envs=4, unroll_length=5,
        batch_size=4, num_minibatches=2, num_updates_per_batch=1, num_evals=1, num_eval_envs=2,
        learning_rate=3e-4, seed=0, run_evals=False)  # brax's evaluator: 2 more programs
    assert all(np.all(np.isfinite(np.asarray(v))) for v in jax.tree.leaves(params))
    policy = make_policy(params, deterministic=True)
    act, _ = policy(jnp.zeros((1, 24)), jax.random.PRNGKey(1))
    assert act.shape == (1, 4) and bool(jnp.all(jnp.isfinite(act)))
