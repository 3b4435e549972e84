"""The episode queue (``evaluate._run_queue``): slots refilled as episodes end give each episode
the result it gets in a slot of its own (the same flat batch), and agree with the nested lockstep
up to round-off. (Other batch widths can round differently: docs/design.md, "Episode queue".)"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from poetjax import evaluate, morphology, policy, terrain

P, R, HORIZON = 6, 2, 60


FIELDS = ("ret", "length", "fell", "finished", "nonfinite", "max_pen", "max_vpen", "max_limit", "final_x")


def _inputs():
    w = 0.3 * jax.random.normal(jax.random.PRNGKey(3), (P, policy.NUM_WEIGHTS))
    return jax.random.PRNGKey(11), w, jnp.tile(morphology.default_legs(), (P, 1)), terrain.flat()


def _run(slots):
    f = jax.jit(functools.partial(evaluate.episodes, rollouts=R, max_steps=HORIZON, slots=slots))
    return f(*_inputs())


@jax.jit
def _flat_lockstep(key, w, legs, params):
    """Every episode in one slot of the queue's flat (P * R,) batch, so none is ever refilled:
    ``episodes``' own key split and initial states, stepped by the queue itself."""
    keys = jax.random.split(key, P * R).reshape(P, R, -1)
    return evaluate._queued(evaluate._initial(keys, legs, params, HORIZON), w, P * R, HORIZON)


@pytest.mark.slow
@pytest.mark.optimized  # bit-identity of two programs: holds for optimised code
def test_queue_gives_each_episode_its_lockstep_result():
    lock = _run(P * R)  # as many slots as episodes: lockstep (the nested (P, R) vmap)
    flat = _flat_lockstep(*_inputs())
    a = _run(3)  # 3 slots for 12 episodes: each slot refilled about 3 times
    # episodes of different lengths, so slots are refilled at different times
    assert int(lock.length.min()) < HORIZON and int(lock.length.max()) == HORIZON
    # refilled slots give each episode exactly what it gets in a slot of its own (the same flat
    # batch layout, so the same float32 round-off): a wrong refill would swap whole episodes
    for f in FIELDS:
        np.testing.assert_array_equal(getattr(a, f), getattr(flat, f), err_msg=f)
    # against the nested lockstep the round-off differs (the batch layouts do) and these chaotic
    # episodes amplify it: one of the 12 ended 1.3 apart in return after 60 steps at 8ee6233,
    # another falls 2 steps earlier with the sweeps unrolled by 2. At most one episode may part
    # ways; the others agree in length and fall, and in return in total (a wrong owner or key
    # would change most of them)
    same = np.asarray(a.length == lock.length)
    assert same.sum() >= P * R - 1, (a.length, lock.length)
    np.testing.assert_array_equal(a.fell[same], lock.fell[same])
    ret_a, ret_l = np.asarray(a.ret)[same], np.asarray(lock.ret)[same]
    assert abs(ret_a.sum() - ret_l.sum()) < 0.01 * np.abs(ret_l).sum()


def test_queue_slots_rule_and_validation():
    assert evaluate.queue_slots(1536, 128) == 128
    assert evaluate.queue_slots(100, 128) == 100  # fewer episodes than slots: lockstep
    assert evaluate.queue_slots(1536) == (evaluate.CPU_SLOTS if jax.default_backend() == "cpu"
                                          else 1536)
    for bad in (0, -3, 2.5, True):
        with pytest.raises(ValueError, match="slots"):
            evaluate.make_eval_fn(2, 10, 1, bad)


@pytest.mark.slow
@pytest.mark.optimized  # bit-identity of two programs: holds for optimised code
def test_one_queue_over_many_environments_gives_each_environment_its_own_result():
    """``evaluate.episodes_in_envs`` (the physics EvalFn's ``in_envs``, which the report's suites
    use): E populations, each in its own environment, through one queue give every individual the
    fitness ``episodes`` gives it in that environment alone with the same slots and key, bit for
    bit (a wrong key, owner or environment row would change most of them); ``score_in_envs``
    chunked over environments (the last chunk padded) gives the best of each."""
    from poetjax.analysis import scoring
    from poetjax.ordered import ordered_mean

    key, w, legs, _ = _inputs()
    envs = [terrain.flat(), terrain.make(roughness=3.0), terrain.make(stump_height=[0.4, 0.8])]
    e = len(envs)
    ws = jnp.stack([w, w[::-1], 0.5 * w])
    ls = jnp.broadcast_to(legs, (e,) + legs.shape)
    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(e))
    fn = evaluate.make_eval_fn(rollouts=R, max_steps=HORIZON, slots=3)
    one = np.asarray(jax.jit(fn.in_envs)(keys, ws, ls, terrain.stack(envs)))
    alone = jax.jit(functools.partial(evaluate.episodes, rollouts=R, max_steps=HORIZON, slots=3))
    lengths = []
    for i in range(e):
        st = alone(keys[i], ws[i], ls[i], envs[i])
        np.testing.assert_array_equal(one[i], np.asarray(ordered_mean(st.ret)), err_msg=str(i))
        lengths.append(np.asarray(st.length))
    # the environments' episodes end at different steps, so the shared slots mix them
    assert len({int(x.min()) for x in lengths}) > 1 and max(int(x.max()) for x in lengths) == HORIZON
    got = scoring.score_in_envs(key, ws, ls, terrain.stack(envs), fn, env_batch=2)
    np.testing.assert_array_equal(got, one.max(axis=1))
