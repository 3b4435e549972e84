"""The episode queue (``evaluate._run_queue``): slots refilled as episodes end give each episode
the same result as stepping every episode in lockstep, whatever the slot count."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from poetjax import evaluate, morphology, policy, terrain

P, R, HORIZON = 6, 2, 60


def _run(slots):
    w = 0.3 * jax.random.normal(jax.random.PRNGKey(3), (P, policy.NUM_WEIGHTS))
    legs = jnp.tile(morphology.default_legs(), (P, 1))
    f = jax.jit(functools.partial(evaluate.episodes, rollouts=R, max_steps=HORIZON, slots=slots))
    return f(jax.random.PRNGKey(11), w, legs, terrain.flat())


def test_queue_gives_each_episode_its_lockstep_result():
    lock = _run(P * R)  # as many slots as episodes: lockstep
    a, b = _run(3), _run(5)
    # episodes of different lengths, so slots are refilled at different times
    assert int(lock.length.min()) < HORIZON and int(lock.length.max()) == HORIZON
    for f in ("ret", "length", "fell", "finished", "nonfinite", "max_pen", "max_limit", "final_x"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)
    np.testing.assert_array_equal(a.length, lock.length)
    np.testing.assert_array_equal(a.fell, lock.fell)
    # float32 round-off only (the batch layouts differ): a wrong refill would swap whole episodes
    np.testing.assert_allclose(a.ret, lock.ret, rtol=1e-3, atol=0.05)
    np.testing.assert_allclose(a.final_x, lock.final_x, atol=0.01)


def test_queue_slots_rule_and_validation():
    assert evaluate.queue_slots(1536, 128) == 128
    assert evaluate.queue_slots(100, 128) == 100  # fewer episodes than slots: lockstep
    assert evaluate.queue_slots(1536) == (evaluate.CPU_SLOTS if jax.default_backend() == "cpu"
                                          else 1536)
    for bad in (0, -3, 2.5, True):
        with pytest.raises(ValueError, match="slots"):
            evaluate.make_eval_fn(2, 10, 1, bad)
