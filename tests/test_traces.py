"""Every generation compiles once: ``chex.assert_max_traces`` around a GA generation, an ES
generation, POET's step (jitted per schedule, as the runner's stored programs are, and eagerly, as
the runner's lone runs call it) and the Static and RRI steps, each called for several generations
whose state values change (generation counter, environment index, hardening, transfers) but whose
avals must not (a weak type or dtype drifting between generations would retrace: the assertion
fails). Small sizes and a stand-in fitness (``fake_eval_fn`` below), no physics."""

import chex
import jax
import jax.numpy as jnp
import pytest

from poetjax import curricula, es, ga, poet, terrain
from poetjax.poet import generation as poet_generation

GCFG = ga.GAConfig(pop_size=8)
FLAT = terrain.flat()
POET_CFG = poet.POETConfig(max_pairs=2, transfer_every=2, create_every=40, num_children=2,
                           max_admitted=1, archive_capacity=4, repro_threshold=-1e9, ga=GCFG)


def fake_eval_fn(key, weights, legs, env):
    """A cheap stand-in fitness (P,): closeness of the weights to 0.1, the roughness and a little
    noise, so that selection, transfers and scores have something to act on."""
    noise = 0.01 * jax.random.normal(key, weights.shape[:1])
    return -jnp.mean((weights - 0.1) ** 2, axis=-1) - 0.1 * env.roughness + noise


@pytest.fixture(autouse=True)
def _fresh_trace_counter():
    chex.clear_trace_counter()
    yield
    chex.clear_trace_counter()


def _run(step, state, n):
    for _ in range(n):
        state, _ = step(state)
    return jax.block_until_ready(state)


def test_ga_generation_traces_once():
    gen = jax.jit(chex.assert_max_traces(
        lambda k, p: ga.generation(k, p, FLAT, GCFG, fake_eval_fn), n=1))
    pop = ga.init(jax.random.PRNGKey(0), GCFG)
    for k in jax.random.split(jax.random.PRNGKey(1), 3):
        pop, _ = gen(k, pop)


def test_es_generation_traces_once():
    cfg = es.ESConfig(antithetic_pairs=4)
    gen = jax.jit(chex.assert_max_traces(
        lambda k, s: es.generation(k, s, FLAT, cfg, fake_eval_fn), n=1))
    state = es.init(jax.random.PRNGKey(0), cfg)
    for k in jax.random.split(jax.random.PRNGKey(1), 3):
        state, _ = gen(k, state)
    assert int(state.step) == 3


def test_poet_step_traces_once_per_schedule():
    """Generations 0..3 (a transfer at 2, the root pair alone: capacity 1): one program per
    schedule, as the runner's stored programs; the plain one serves 0, 1 and 3. chex counts the traces of ``one`` over both
    programs together, and each is traced at least once, so at most 2 means once each."""
    programs = {}

    def program(dispatch):
        if dispatch not in programs:
            def one(s):
                return poet.step(s, POET_CFG, fake_eval_fn, dispatch=dispatch)
            programs[dispatch] = jax.jit(chex.assert_max_traces(one, n=2))
        return programs[dispatch]

    st = poet.init(jax.random.PRNGKey(0), POET_CFG)
    seen = []
    for _ in range(4):
        dispatch = poet.schedule(st, POET_CFG)
        seen.append(dispatch)
        st, _ = program(dispatch)(st)
    assert seen == [(False, False, 1), (False, False, 1), (True, False, 1), (False, False, 1)]
    assert int(st.generation) == 4 and len(programs) == 2


def test_eager_poet_steps_train_and_summarise_with_one_trace(monkeypatch):
    """The eager step's jitted training and metrics pieces keep one trace over 4 generations,
    a transfer generation included (its info has the avals of the empty one)."""
    monkeypatch.setattr(poet_generation, "_train_step_jit", jax.jit(
        chex.assert_max_traces(poet.train_step, n=1), static_argnames=("cfg", "eval_fn", "capacity")))
    monkeypatch.setattr(poet_generation, "_summary_jit", jax.jit(
        chex.assert_max_traces(poet._summary, n=1), static_argnames=("cfg",)))
    st = _run(lambda s: poet.step(s, POET_CFG, fake_eval_fn), poet.init(jax.random.PRNGKey(0),
                                                                        POET_CFG), 4)
    assert int(st.generation) == 4 and int(st.evals_transfer) > 0


def test_static_step_traces_once():
    cfg = curricula.StaticConfig(ga=GCFG)
    step = jax.jit(chex.assert_max_traces(
        lambda s: curricula.Static.step(s, cfg, fake_eval_fn), n=1))
    st = _run(step, curricula.Static.init(jax.random.PRNGKey(0), cfg), 3)
    assert int(st.generation) == 3


def test_rri_step_traces_once_across_environments_and_hardening():
    cfg = curricula.RRIConfig(block=1, harden_threshold=-1e9, ga=GCFG)  # every step hardens
    step = jax.jit(chex.assert_max_traces(
        lambda s: curricula.RRI.step(s, cfg, fake_eval_fn), n=1))
    st = _run(step, curricula.RRI.init(jax.random.PRNGKey(0), cfg), 3)
    assert jnp.asarray(st.hardenings).tolist() == [0, 1, 1, 0, 0]
